"""The Blender layer: everything that imports ``bpy`` lives in this package.

* :mod:`.rig`: recognise SMPL-X armatures (``detect_rig``, ``find_smplx_armature``).
* :mod:`.action_io`: ``read_action`` (action -> Clip) and ``write_action`` (Clip -> new action).
* :mod:`.neutral_rig`: ``create_neutral_rig`` (an SMPL-X-named armature without SMPL-X files).
* :mod:`.compat`: Blender 4.2 / 4.4 / 5.0 action API differences.

Submodules are imported on demand (``from motionrefit_addon.blender import action_io``), so
importing this package does not import ``bpy``.
"""
