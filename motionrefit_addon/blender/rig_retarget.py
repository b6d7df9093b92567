"""Any humanoid armature (Mixamo, Unreal, Auto-Rig Pro deform bones, CMU/Bandai BVH imports, ...)
<-> a Clip, through the rig maps (:mod:`..core.rigmap`) and the bpy-free retargeting
(:mod:`..core.retarget`). SMPL-X armatures keep their own reader (:mod:`.action_io`).

* :func:`detect_humanoid` matches the armature's bone names (order-free, prefixes tolerated)
  and hierarchy; the :class:`~..core.rigmap.RigMatch` reports what matched.
* :func:`read_rig_action` samples every bone's pose basis from the action's F-curves in bulk
  (the same sampling as the SMPL-X reader), or, with ``evaluate=True`` (rigs whose bones are
  driven by constraints), from Blender's evaluated pose frame by frame; returns the Clip and the
  :class:`~..core.retarget.Retarget` that writes it back.
* :func:`write_rig_action` keys an (edited) clip as a NEW action on the rig's own bones: only
  bones whose pose changed get new keys (every frame, in the bone's rotation mode; the pelvis
  bone also its location); every other F-curve -- unmapped bones (fingers, face, props, twist
  and helper bones, folded spine bones, ``root``) and mapped bones the edit left alone -- is
  copied key for key from the source action. The source action is never modified.

Units: metres per armature unit are the object scale times the scene unit scale; when that
gives a leg far from human size (e.g. a centimetre BVH imported at scale 1), the unit is guessed
like for BVH files (:func:`..io.humanoid_bvh.guess_unit`); writing back undoes the same factor.
Limits: pose-bone scale, NLA and object animation are not read; driven (constraint) rigs are read
with ``evaluate=True`` but written only on bones whose own keys drive them.
"""
from __future__ import annotations

import numpy as np

import bpy

from ..core.axes import MODEL_FROM_BLENDER
from ..core.clip import Clip
from ..core import quaternion as Q
from ..core.retarget import Retarget, RigMotion, clip_to_rig, rig_to_clip
from ..core.rigmap import RigMatch, detect_rig_map
from ..io.humanoid_bvh import guess_unit, rig_leg_length
from . import compat
from .action_io import (_channels, _curve_map, _quaternions_to_mode, _read_rotation, _rotation_property,
                        _sample_curves)
from .rig import RigError, object_scale_rotation, scene_fps, scene_of

__all__ = ["detect_humanoid", "is_humanoid_armature", "rig_motion", "read_rig_action", "write_rig_action", "bone_order"]


def bone_order(obj) -> list:
    """The armature's bone names, parents before children."""
    out = []

    def visit(bone):
        out.append(bone.name)
        for child in bone.children:
            visit(child)

    for bone in obj.data.bones:
        if bone.parent is None:
            visit(bone)
    return out


def detect_humanoid(obj, rig_map="auto") -> RigMatch:
    """The best rig-map match of the armature ``obj`` (check ``.complete``; ``.report()``)."""
    if obj is None or getattr(obj, "type", None) != "ARMATURE":
        raise RigError(f"'{getattr(obj, 'name', obj)}' is not an armature: select the character's armature")
    bones = obj.data.bones
    parents = {b.name: (b.parent.name if b.parent is not None else None) for b in bones}
    return detect_rig_map([b.name for b in bones], parents, rig_map=rig_map)


def is_humanoid_armature(obj) -> bool:
    """True if a rig map recognises every required joint of armature ``obj``."""
    try:
        return detect_humanoid(obj).complete
    except RigError:
        return False


def _frame_range(action) -> tuple[int, int]:
    if getattr(action, "use_frame_range", False):
        return int(round(action.frame_start)), int(round(action.frame_end))
    lo, hi = action.frame_range
    return int(np.floor(lo + 1e-4)), int(np.ceil(hi - 1e-4))


def _rest_local(obj, names) -> np.ndarray:
    bones = obj.data.bones
    out = np.empty((len(names), 4, 4))
    for i, n in enumerate(names):
        b = bones[n]
        m = np.array(b.matrix_local, dtype=np.float64)
        out[i] = m if b.parent is None else np.linalg.inv(np.array(b.parent.matrix_local, dtype=np.float64)) @ m
    return out


def _orthonormal(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    return u @ vt


def rig_motion(obj, match: RigMatch, action=None, frame_range=None, *, evaluate: bool = False) -> RigMotion:
    """The armature's bones and motion under ``action`` (default: its assigned action) as a
    :class:`RigMotion` (model axes, metres; see the module docstring for units)."""
    if obj.mode == "EDIT":
        raise RigError(f"Armature '{obj.name}' is in Edit Mode; switch to Object or Pose Mode")
    if action is None:
        action = compat.assigned_action(obj)
        if action is None:
            raise RigError(f"Armature '{obj.name}' has no action: assign one (Dope Sheet > Action Editor)")
    first, last = frame_range if frame_range is not None else _frame_range(action)
    if last < first:
        raise ValueError(f"frame_range {first}..{last} is empty")
    frames = np.arange(int(first), int(last) + 1, dtype=np.float64)
    names = bone_order(obj)
    parents = tuple(names.index(obj.data.bones[n].parent.name) if obj.data.bones[n].parent else -1 for n in names)
    rest_local = _rest_local(obj, names)
    F, B = len(frames), len(names)
    pose_bones = obj.pose.bones
    basis_rot = np.empty((F, B, 3, 3))
    basis_loc = np.empty((F, B, 3))
    if evaluate:
        scene = scene_of(obj)
        keep = scene.frame_current
        world = np.empty((F, B, 4, 4))
        try:
            for k, f in enumerate(frames):
                scene.frame_set(int(f))
                for i, n in enumerate(names):
                    world[k, i] = np.array(pose_bones[n].matrix, dtype=np.float64)
        finally:
            scene.frame_set(keep)
        for i, p in enumerate(parents):
            frame = rest_local[i] if p < 0 else world[:, p] @ rest_local[i]
            local = np.linalg.inv(frame) @ world[:, i]
            basis_rot[:, i] = _orthonormal(local[..., :3, :3])
            basis_loc[:, i] = local[..., :3, 3]
    else:
        if compat.assigned_action(obj) is not action and obj.animation_data is None:
            obj.animation_data_create()
        paths = set()
        for n in names:
            paths.add(compat.bone_data_path(n, _rotation_property(pose_bones[n])[0]))
            paths.add(compat.bone_data_path(n, "location"))
        sampled = _sample_curves(action, obj, _curve_map(action, obj), paths, frames)
        for i, n in enumerate(names):
            pb = pose_bones[n]
            basis_rot[:, i] = Q.to_matrix(_read_rotation(pb, sampled, F))
            if obj.data.bones[n].use_connect:  # Blender ignores a connected bone's location
                basis_loc[:, i] = 0.0
            else:
                basis_loc[:, i] = _channels(sampled, compat.bone_data_path(n, "location"), 3, pb.location, F)
    s, rot, t = object_scale_rotation(obj)
    scene = scene_of(obj)
    unit = float(scene.unit_settings.scale_length) if scene is not None else 1.0
    unit = unit or 1.0
    scale = s * unit
    rest = np.empty((B, 4, 4))
    for i, p in enumerate(parents):
        rest[i] = rest_local[i] if p < 0 else rest[p] @ rest_local[i]
    leg = rig_leg_length({j: rest[names.index(b), :3, 3] for j, b in match.bones.items()
                          if j.split("_")[-1] in ("hip", "knee", "ankle")}) * scale
    factor, how = guess_unit(leg)
    if how not in ("m",):
        scale *= factor
    return RigMotion(names=tuple(names), parents=parents, rest_local=rest_local, basis_rot=basis_rot,
                     basis_loc=basis_loc, to_model=MODEL_FROM_BLENDER @ rot, scale=scale,
                     origin=unit * (MODEL_FROM_BLENDER @ t), fps=scene_fps(scene), start_frame=int(first),
                     meta={"name": action.name, "object": obj.name, "action": action.name,
                           "unit": "m" if how == "m" else how})


def read_rig_action(obj, action=None, frame_range=None, *, rig_map="auto", evaluate: bool | None = None,
                    match: RigMatch | None = None) -> tuple[Clip, Retarget]:
    """``(clip, retarget)`` of any humanoid armature. ``evaluate`` (default: when a mapped bone has
    constraints) reads Blender's evaluated pose instead of the F-curves. Raises
    :class:`~..core.rigmap.RigMapError` listing the joints that could not be matched."""
    match = match or detect_humanoid(obj, rig_map)
    match.require_complete(f"Armature '{obj.name}'")
    if evaluate is None:
        evaluate = any(len(obj.pose.bones[b].constraints) for b in match.bones.values())
    motion = rig_motion(obj, match, action, frame_range, evaluate=evaluate)
    clip, state = rig_to_clip(motion, match)
    return clip.with_(meta={**clip.meta, "source": "blender", "object": obj.name,
                            "action": motion.meta["action"]}), state


_KEY_PROPS = (("co", 2, np.float32), ("handle_left", 2, np.float32), ("handle_right", 2, np.float32),
              ("interpolation", 1, np.int32), ("handle_left_type", 1, np.int32),
              ("handle_right_type", 1, np.int32), ("easing", 1, np.int32))


def _copy_fcurve(src, dst) -> None:
    n = len(src.keyframe_points)
    dst.keyframe_points.add(n)
    for prop, width, dtype in _KEY_PROPS:
        buf = np.empty(n * width, dtype=dtype)
        src.keyframe_points.foreach_get(prop, buf)
        dst.keyframe_points.foreach_set(prop, buf)
    dst.extrapolation = src.extrapolation
    dst.mute = src.mute
    dst.update()


def _bone_of(data_path: str) -> tuple[str | None, str]:
    if not data_path.startswith('pose.bones["'):
        return None, data_path
    end = data_path.find('"]', 12)
    name = data_path[12:end].replace('\\"', '"').replace("\\\\", "\\")
    return name, data_path[end + 3:]


def write_rig_action(obj, state: Retarget, clip: Clip, name: str, *, source_action=None, assign: bool = True,
                     interpolation: str = "LINEAR"):
    """Key ``clip`` (read from this rig by :func:`read_rig_action`, possibly edited) as a NEW action
    ``name`` on the rig's own bones and return it (see the module docstring)."""
    if source_action is None:
        source_action = bpy.data.actions.get(state.motion.meta.get("action", "")) or compat.assigned_action(obj)
    motion = state.motion
    rot, loc, changed = clip_to_rig(state, clip)
    frames = np.arange(motion.start_frame, motion.start_frame + motion.num_frames, dtype=np.float64)
    pose_bones = obj.pose.bones
    new_channels: dict[tuple[str, str], np.ndarray] = {}
    for b in np.nonzero(changed)[0]:
        bone = motion.names[b]
        pb = pose_bones[bone]
        prop = _rotation_property(pb)[0]
        new = rot[:, b]
        if not np.allclose(new, motion.basis_rot[:, b], atol=1e-9, rtol=0):
            new_channels[(bone, prop)] = _quaternions_to_mode(Q.from_matrix(new), new, pb.rotation_mode)
        if not np.allclose(loc[:, b], motion.basis_loc[:, b], atol=1e-9, rtol=0):
            if obj.data.bones[bone].use_connect:
                raise RigError(f"Bone '{bone}' (the pelvis) is connected to its parent, so it cannot move: "
                               "disconnect it (Edit Mode > Bone Properties > Relations > Connected off) and "
                               "run the edit again, or use Keep Root Path")
            new_channels[(bone, "location")] = loc[:, b]
    ipo = compat.interpolation_value(interpolation)
    if source_action is not None:
        source_action.use_fake_user = True
    writer = compat.FCurveWriter(name)
    written = set()
    for fc in (compat.action_fcurves(source_action, obj) if source_action is not None else ()):
        bone, prop = _bone_of(fc.data_path)
        group = fc.group.name if getattr(fc, "group", None) is not None else (bone or "Object")
        if (bone, prop) in new_channels:
            continue
        _copy_fcurve(fc, writer.new(fc.data_path, fc.array_index, group))
        written.add((fc.data_path, fc.array_index))
    co = np.empty(2 * len(frames), dtype=np.float32)
    co[0::2] = frames
    ipos = np.full(len(frames), ipo, dtype=np.int32)
    for (bone, prop), values in new_channels.items():
        path = compat.bone_data_path(bone, prop)
        for c in range(values.shape[1]):
            fc = writer.new(path, c, bone)
            co[1::2] = values[:, c]
            fc.keyframe_points.add(len(frames))
            fc.keyframe_points.foreach_set("co", co)
            fc.keyframe_points.foreach_set("interpolation", ipos)
            fc.update()
    action = writer.action
    action.use_fake_user = True
    if assign:
        writer.assign(obj)
    return action
