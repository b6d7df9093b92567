"""The mesh in a MotionReFit USD export, through Blender's own USD exporter (``wm.usd_export``).

The project's UsdSkel writer (:func:`motionrefit_addon.io.usd.write_usd_skel`) writes skeletons and
animations only (SMPL-X joints, model-space data, the edit's settings as ``customData``). When the user asks
for the mesh, this module lets Blender write what it knows best -- the armature with its meshes, skinning,
materials and UVs -- and puts it into the same file:

1. ``wm.usd_export`` writes the armature and its meshes (:func:`rig_meshes`; ``selected_objects_only``,
   ``export_armatures``, ``export_animation``) to a temporary ``.usdc`` next to the output, over the frames of
   the armature's **active** action (the scene's frame range is set to them for the export and put back).
   It runs headless in the bpy modules of Blender 4.2.23, 5.0.1 and 5.2.3 alike (``tests/ui/test_panel.py``).
2. Its ``/root`` prim is copied (``Sdf.CopySpec``, which remaps the skinning relationships) to
   ``/MotionReFit/Mesh/Blender`` of the MotionReFit stage before that is saved; for a Y-up file the
   ``/MotionReFit/Mesh`` Xform gets the Blender-to-model rotation, so the mesh stands where the skeletons
   stand. The temporary file is removed; the result is one self-contained file.

So the file holds two skeletons: the MotionReFit one(s) per exported action under ``/MotionReFit/<action>``,
and Blender's (bone names, bound to the mesh, animated by the active action) under ``/MotionReFit/Mesh/Blender``.
Textures Blender copies for its materials land in a ``textures`` folder next to the output, as with
File > Export > Universal Scene Description.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from ..core.atomic import temp_path
from ..core.axes import MODEL_FROM_BLENDER

#: Where Blender's export is put in the MotionReFit stage: its ``/root`` becomes ``MESH_PATH`` inside the
#: ``MESH_PRIM`` Xform (which carries the axis change of a Y-up file).
MESH_PRIM = "/MotionReFit/Mesh"
MESH_PATH = MESH_PRIM + "/Blender"
_BLENDER_ROOT = "/root"


def rig_meshes(obj, view_layer=None) -> list:
    """The meshes that move with armature ``obj``: its (grand)children and every mesh whose Armature
    modifier uses it, among the objects of ``view_layer`` (default: the current one; Blender exports only
    what it can select), sorted by name."""
    objects = (view_layer or bpy.context.view_layer).objects
    children = set(obj.children_recursive)
    return sorted((o for o in objects if o.type == "MESH" and (
        o in children or any(m.type == "ARMATURE" and m.object == obj for m in o.modifiers))),
        key=lambda o: o.name)


def export_blender_usd(context, obj, meshes, path: Path, frames: tuple[int, int]) -> Path:
    """``wm.usd_export`` of ``obj`` and ``meshes`` to ``path`` over ``frames`` (inclusive); selection, active
    object, scene frame range and current frame are put back afterwards."""
    scene = context.scene
    view_layer = context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    state = (scene.frame_start, scene.frame_end, scene.frame_current)
    try:
        for o in selected:
            o.select_set(False)
        for o in (obj, *meshes):
            o.select_set(True)
        view_layer.objects.active = obj
        scene.frame_start, scene.frame_end = int(frames[0]), int(frames[1])
        result = bpy.ops.wm.usd_export(filepath=str(path), check_existing=False, selected_objects_only=True,
                                       export_animation=True, export_armatures=True, export_meshes=True,
                                       root_prim_path=_BLENDER_ROOT)
    finally:
        for o in view_layer.objects:
            o.select_set(o in selected)
        view_layer.objects.active = active
        scene.frame_start, scene.frame_end = state[0], state[1]
        scene.frame_set(state[2])
    if "FINISHED" not in result or not path.is_file():
        raise OSError(f"Blender's USD exporter did not write {path.name} ({result})")
    return path


class MeshExport:
    """Blender's export of the rig's meshes, for :func:`write_usd_skel`'s ``before_save``; a context manager
    that removes its temporary file::

        with MeshExport(context, obj, meshes, out, frames, up_axis) as mesh:
            write_usd_skel(clips, out, up_axis=up_axis, before_save=mesh.add_to)
    """

    def __init__(self, context, obj, meshes, output: Path, frames: tuple[int, int], up_axis: str = "Z"):
        self.up_axis = up_axis.upper()
        self.tmp = temp_path(output.with_name(f"{output.stem}_mesh.usdc"))
        try:
            export_blender_usd(context, obj, meshes, self.tmp, frames)
        except BaseException:
            self.__exit__()
            raise

    def add_to(self, stage) -> None:
        from pxr import Gf, Sdf, UsdGeom
        layer = Sdf.Layer.OpenAsAnonymous(str(self.tmp))  # not the registry: a later export reuses this name
        if layer is None or not layer.GetPrimAtPath(_BLENDER_ROOT):
            raise OSError(f"Blender's USD export {self.tmp.name} has no {_BLENDER_ROOT} prim")
        wrapper = UsdGeom.Xform.Define(stage, MESH_PRIM)
        wrapper.GetPrim().SetCustomDataByKey("motionrefit:source",
                                             "Blender wm.usd_export of the armature and its meshes (active action)")
        if self.up_axis == "Y":
            m = np.eye(4)
            m[:3, :3] = MODEL_FROM_BLENDER.T  # Gf matrices act on row vectors
            wrapper.AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
        if not Sdf.CopySpec(layer, _BLENDER_ROOT, stage.GetRootLayer(), MESH_PATH):
            raise OSError(f"could not copy Blender's mesh export into {MESH_PATH}")

    def __enter__(self) -> "MeshExport":
        return self

    def __exit__(self, *_exc) -> None:
        for extra in (self.tmp, self.tmp.with_name(self.tmp.name + "@")):
            if extra.exists():
                os.unlink(extra)
