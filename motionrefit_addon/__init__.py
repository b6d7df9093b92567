"""MotionReFit for Blender: text-instructed editing of SMPL-X armature actions.

This package is at once a Blender extension (``register``/``unregister`` below) and a plain
Python package: ``motionrefit_addon.core`` is bpy-free numpy code, importable anywhere.
Nothing here imports ``bpy`` at module level.
"""

__version__ = "0.1.0"


def register() -> None:
    from .blender import registration
    registration.register()


def unregister() -> None:
    from .blender import registration
    registration.unregister()
