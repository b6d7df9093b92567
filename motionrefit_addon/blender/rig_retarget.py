"""Any humanoid armature (Mixamo, Unreal, Auto-Rig Pro deform bones, CMU/Bandai BVH imports, ...)
<-> a Clip, through the rig maps (:mod:`..core.rigmap`) and the bpy-free retargeting
(:mod:`..core.retarget`). SMPL-X armatures keep their own reader (:mod:`.action_io`).

* :func:`detect_humanoid` matches the armature's bone names (order-free, prefixes tolerated)
  and hierarchy; the :class:`~..core.rigmap.RigMatch` reports what matched.
* :func:`read_rig_action` samples every bone's pose basis from the action's F-curves in bulk
  (the same sampling as the SMPL-X reader), or, with ``evaluate=True`` (rigs whose bones are
  driven by constraints), from Blender's evaluated pose frame by frame; returns the Clip and the
  :class:`~..core.retarget.Retarget` that writes it back.
* :func:`write_rig_action` keys an (edited) clip as a NEW action on the rig's own bones (a
  generated Rigify rig: on its FK controls, :func:`write_rigify_fk_action`): only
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
from ..core.rigmap import RigMatch
from ..io.humanoid_bvh import guess_unit, rig_leg_length
from . import compat
from .action_io import (_channels, _curve_map, _quaternions_to_mode, _read_rotation,
                        _rotation_property, _sample_curves, finish_action, key_bone_channels)
from .edit_keys import Channel, bone_of, channel_path, copy_fcurve, write_edit_channels
from .rig import RigError, object_scale_rotation, scene_fps, scene_of
from .rig_support import (RIGIFY_FK_CONTROLS, RIGIFY_FK_LEVELS, RIGIFY_IK_FK,  # noqa: F401
                          RIGIFY_LOCATION_CONTROLS, driven_bones, humanoid_match, rig_support, rigify_prefix)

__all__ = ["detect_humanoid", "is_humanoid_armature", "write_rigify_fk_action", "RIGIFY_FK_LEVELS", "rig_motion", "read_rig_action", "write_rig_action", "bone_order"]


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
    """The best rig-map match of the armature ``obj`` (check ``.complete``; ``.report()``); with
    ``rig_map="auto"`` completed by the mapping stored in the Rig Mapping panel
    (:func:`.rig_support.humanoid_match`)."""
    if obj is None or getattr(obj, "type", None) != "ARMATURE":
        raise RigError(f"'{getattr(obj, 'name', obj)}' is not an armature: select the character's armature")
    return humanoid_match(obj, rig_map)


def is_humanoid_armature(obj) -> bool:
    """True if armature ``obj`` is a humanoid other than SMPL-X that can be edited
    (:func:`.rig_support.rig_support`: every required joint mapped, a writable rig)."""
    return rig_support(obj).kind == "humanoid"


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


_bone_of = bone_of


def write_rig_action(obj, state: Retarget, clip: Clip, name: str, *, source_action=None, assign: bool = True,
                     interpolation: str = "LINEAR", keys=None, edit_range=None):
    """Key ``clip`` (read from this rig by :func:`read_rig_action`, possibly edited) as a NEW action
    ``name`` on the rig's own bones and return it (see the module docstring). ``keys``
    (an :class:`~.edit_keys.KeyReduction`) and ``edit_range``: key the changed bones like
    :func:`~.action_io.write_action` does (reduced Bézier keys inside the range, the source's keys
    outside); ``None``: every frame, with ``interpolation``."""
    if rigify_prefix(obj, state.match) is not None:  # a generated Rigify rig: its controls
        return write_rigify_fk_action(obj, state, clip, name, source_action=source_action, assign=assign,
                                      keys=keys, edit_range=edit_range)
    driven = driven_bones(obj, state.mapped_bones)
    if driven:
        raise RigError(f"Armature '{obj.name}': the bones {', '.join(driven[:4])}{', ...' if len(driven) > 4 else ''} "
                       "are driven by constraints, so keys on them would not play; writing onto a control rig is "
                       "supported for Rigify only: bake the motion onto the deform skeleton first")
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
    if keys is not None:
        report = _write_edit(writer, obj, source_action, frames, new_channels, motion, edit_range, keys)
        return finish_action(writer, obj, report, assign)
    written = set()
    for fc in (compat.action_fcurves(source_action, obj) if source_action is not None else ()):
        bone, prop = _bone_of(fc.data_path)
        group = fc.group.name if getattr(fc, "group", None) is not None else (bone or "Object")
        if (bone, prop) in new_channels:
            continue
        copy_fcurve(fc, writer.new(fc.data_path, fc.array_index, group))
        written.add((fc.data_path, fc.array_index))
    key_bone_channels(writer, frames, [(bone, prop, values) for (bone, prop), values in new_channels.items()], ipo)
    action = writer.action
    action.use_fake_user = True
    if assign:
        writer.assign(obj)
    return action


def _source_channels(obj, source_action, frames, wanted) -> dict:
    """``{(bone, prop): (F, C) values}`` of the source action's curves for ``wanted`` (bone, prop) pairs."""
    if source_action is None:
        return {}
    pose_bones = obj.pose.bones
    paths = {channel_path(bone, prop): (bone, prop) for bone, prop in wanted}
    sampled = _sample_curves(source_action, obj, _curve_map(source_action, obj), set(paths), frames)
    out = {}
    for path, (bone, prop) in paths.items():
        if prop.startswith('["'):   # a custom property (Rigify's IK/FK switch)
            current = (pose_bones[bone].get(prop[2:-2], 0.0),)
        else:
            current = getattr(pose_bones[bone], prop)
        out[(bone, prop)] = _channels(sampled, path, len(current), current, len(frames))
    return out


def _write_edit(writer, obj, source_action, frames, new_channels: dict, motion, edit_range, keys):
    """The edit path of the rig writers: ``new_channels`` ``{(bone, prop): (F, C) values}`` (rotation in
    the bone's mode, ``location`` in armature units, ``["IK_FK"]`` switches) through
    :func:`~.edit_keys.write_edit_channels`."""
    frames = np.asarray(frames, dtype=np.float64)
    ia = 0 if edit_range is None else int(np.clip(edit_range[0] - frames[0], 0, len(frames) - 1))
    sources = _source_channels(obj, source_action, frames, list(new_channels))
    pose_bones = obj.pose.bones
    channels = []
    for (bone, prop), values in new_channels.items():
        src = sources.get((bone, prop))
        if prop == "location":
            kind = "location"
        elif prop == '["IK_FK"]':
            kind = "scalar"
        else:
            kind = pose_bones[bone].rotation_mode
            # continuous over time, and continuing the source's branch / hemisphere into the range
            q = _read_rotation_values(values, kind)
            values = np.array(values, dtype=np.float64)
            ref = None if src is None else src[max(ia - 1, 0)]
            values[ia:] = _quaternions_to_mode(q[ia:], Q.to_matrix(q[ia:]), kind, reference=ref)
            if src is not None and ia:
                values[:ia] = src[:ia]
        channels.append(Channel(bone=bone, prop=prop, kind=kind, values=np.asarray(values, dtype=np.float64),
                                source=src, cm_per_unit=100.0 * motion.scale))
    curves = compat.action_fcurves(source_action, obj) if source_action is not None else []
    return write_edit_channels(writer, curves, frames, channels, edit_range=edit_range, reduction=keys)


def _read_rotation_values(values, mode):
    from ..core.keys import mode_quaternions
    return mode_quaternions(np.asarray(values, dtype=np.float64), mode)


# --------------------------------------------------------------------------------------
# Control rigs (Rigify): write where the rig is animated
# --------------------------------------------------------------------------------------
def write_rigify_fk_action(obj, state: Retarget, clip: Clip, name: str, *, source_action=None, passes: int = 1,
                           assign: bool = True, keys=None, edit_range=None):
    """Key ``clip`` on a generated Rigify rig's FK controls (``torso``, ``chest``, ``spine_fk.003``, ``neck``,
    ``head``, ``shoulder.*``, ``*_fk.*``) and the lower spine's tweak bones (``tweak_spine.001/.002``) as a NEW
    action, with the limbs switched to FK (``IK_FK`` = 1) over the clip's frames, so the ``ORG-`` bones (and
    the ``DEF-`` bones that follow them) take the clip's pose.

    Per frame the controls are solved level by level (:data:`RIGIFY_FK_LEVELS`, parents first)
    against Blender's own evaluation of the rig (``passes`` sweeps; each sets a control so that its
    ORG bone lands on the target, as the rig's constraints carry it); every other curve (fingers, face,
    IK controls, the other tweaks) is copied from the source action. The targets are the clip's joint
    frames at the clip's joint positions (:func:`..core.retarget.mapped_heads`): Rigify's ORG spine bones
    do not hang under each other (``ORG-spine.003`` sits under ``tweak_spine.003``/``spine_fk.003`` and the
    torso-chest interpolation), so ``chest`` gives the chest's rotation, ``spine_fk.003`` (rotation and
    location) puts it where the clip has it, and the tweaks (rotation and location) bend
    ``ORG-spine.001/.002``. Every body joint is then met (< 0.01 mm on the test's edit; 4.2 cm above the
    waist when only torso and chest were keyed).
    Cost: one evaluation of the rig per level and frame (about 0.1-0.4 s a frame for the human rig).
    ``keys``/``edit_range`` (see :func:`write_rig_action`): only the frames of the range are solved, and the
    controls (and switches) are keyed like every other edit (:mod:`.edit_keys`)."""
    if source_action is None:
        source_action = bpy.data.actions.get(state.motion.meta.get("action", "")) or compat.assigned_action(obj)
    motion = state.motion
    pose_bones = obj.pose.bones
    prefix = rigify_prefix(obj, state.match) or ""
    pairs = [(prefix + org, ctrl) for org, ctrl in RIGIFY_FK_CONTROLS
             if prefix + org in pose_bones and ctrl in pose_bones]
    if len(pairs) < len(RIGIFY_FK_CONTROLS):
        missing = sorted({c for o, c in RIGIFY_FK_CONTROLS} - {c for _, c in pairs})
        raise RigError(f"Armature '{obj.name}' lacks the Rigify FK controls {', '.join(missing)}: regenerate it "
                       "from the human meta-rig, or bake the edit onto its DEF- bones")
    from ..core.retarget import mapped_heads, world_transforms
    rot, loc, _ = clip_to_rig(state, clip)
    wr, wp = world_transforms(motion.rest_local, motion.parents, rot, loc)
    wp[:, list(state.bones)] = mapped_heads(state, clip)  # the ORG bones do not hang under each other
    target = {org: np.concatenate([np.concatenate([wr[:, motion.index(org)], wp[:, motion.index(org), :, None]], -1),
                                   np.tile([[[0.0, 0.0, 0.0, 1.0]]], (motion.num_frames, 1, 1))], 1)
              for org, _ in pairs}
    frames = np.arange(motion.start_frame, motion.start_frame + motion.num_frames)
    scene = scene_of(obj)
    layer = bpy.context.view_layer
    keep_frame = scene.frame_current
    modes = {ctrl: pose_bones[ctrl].rotation_mode for _, ctrl in pairs}
    values = {ctrl: [] for _, ctrl in pairs}
    locations = {ctrl: [] for _, ctrl in pairs}
    saved_switch = {b: pose_bones[b].get("IK_FK") for b in RIGIFY_IK_FK if b in pose_bones}
    solve = np.ones(len(frames), dtype=bool)
    if keys is not None and edit_range is not None:
        solve = (frames >= edit_range[0]) & (frames <= edit_range[1])
    try:
        for k, f in enumerate(frames):
            if not solve[k]:
                continue
            scene.frame_set(int(f))
            for b in saved_switch:
                pose_bones[b]["IK_FK"] = 1.0
            for _ in range(max(1, passes)):
                for level in RIGIFY_FK_LEVELS:
                    layer.update()
                    for org, ctrl in level:
                        org = prefix + org
                        a_org = np.array(pose_bones[org].matrix, dtype=np.float64)
                        a_ctl = np.array(pose_bones[ctrl].matrix, dtype=np.float64)
                        pb = pose_bones[ctrl]
                        pb.matrix = _mathutils_matrix(target[org][k] @ np.linalg.inv(a_org) @ a_ctl)
                        if ctrl not in RIGIFY_LOCATION_CONTROLS:
                            pb.location = (0.0, 0.0, 0.0)
            layer.update()
            for _, ctrl in pairs:
                pb = pose_bones[ctrl]
                prop = _rotation_property(pb)[0]
                values[ctrl].append(tuple(getattr(pb, prop)))
                locations[ctrl].append(tuple(pb.location))
    finally:
        for b, v in saved_switch.items():
            if v is not None:
                pose_bones[b]["IK_FK"] = v
        scene.frame_set(keep_frame)
    written = {ctrl for _, ctrl in pairs}
    if source_action is not None:
        source_action.use_fake_user = True
    writer = compat.FCurveWriter(name)
    if keys is not None:
        wanted = [(ctrl, _rotation_property(pose_bones[ctrl])[0]) for _, ctrl in pairs] \
            + [(ctrl, "location") for _, ctrl in pairs if ctrl in RIGIFY_LOCATION_CONTROLS] \
            + [(b, '["IK_FK"]') for b in saved_switch]
        src = _source_channels(obj, source_action, frames.astype(np.float64), wanted)
        new = {}
        for ctrl, prop in wanted:
            full = np.array(src[(ctrl, prop)], dtype=np.float64) if (ctrl, prop) in src else None
            if prop == '["IK_FK"]':
                inside = np.ones((int(solve.sum()), 1))
            elif prop == "location":
                inside = np.array(locations[ctrl], dtype=np.float64)
            else:
                inside = np.array(values[ctrl], dtype=np.float64)
            if full is None:
                full = np.zeros((len(frames), inside.shape[1]))
            full[solve] = inside
            new[(ctrl, prop)] = full
        report = _write_edit(writer, obj, source_action, frames, new, motion, edit_range, keys)
        return finish_action(writer, obj, report, assign)
    switch_paths = {f'pose.bones["{b}"]["IK_FK"]' for b in saved_switch}
    for fc in (compat.action_fcurves(source_action, obj) if source_action is not None else ()):
        bone, prop = _bone_of(fc.data_path)
        if (bone in written and prop in ("location", "rotation_quaternion", "rotation_euler", "rotation_axis_angle")) \
                or fc.data_path in switch_paths:
            continue
        group = fc.group.name if getattr(fc, "group", None) is not None else (bone or "Object")
        copy_fcurve(fc, writer.new(fc.data_path, fc.array_index, group))
    co = np.empty(2 * len(frames), dtype=np.float32)
    co[0::2] = frames
    ipos = np.full(len(frames), compat.interpolation_value("LINEAR"), dtype=np.int32)

    def key(path, index, group, vals):
        fc = writer.new(path, index, group)
        co[1::2] = vals
        fc.keyframe_points.add(len(frames))
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", ipos)
        fc.update()

    for _, ctrl in pairs:
        prop = _rotation_property(pose_bones[ctrl])[0]
        vals = np.array(values[ctrl])
        if modes[ctrl] == "QUATERNION":
            vals = _quaternions_to_mode(vals, None, "QUATERNION")
        for c in range(vals.shape[1]):
            key(compat.bone_data_path(ctrl, prop), c, ctrl, vals[:, c])
        if ctrl in RIGIFY_LOCATION_CONTROLS:
            locs = np.array(locations[ctrl])
            for c in range(3):
                key(compat.bone_data_path(ctrl, "location"), c, ctrl, locs[:, c])
    for b in saved_switch:
        key(f'pose.bones["{b}"]["IK_FK"]', 0, b, np.ones(len(frames)))
    action = writer.action
    action.use_fake_user = True
    if assign:
        writer.assign(obj)
    return action


def _mathutils_matrix(m: np.ndarray):
    from mathutils import Matrix
    return Matrix(m.tolist())
