"""Read an SMPL-X armature's action into a :class:`~motionrefit_addon.core.clip.Clip`, and write
a clip back as a new action.

Both directions work on F-curve arrays (``foreach_get``/``foreach_set``), never by stepping
frames, and use the armature's own rest pose, whatever its proportions and bone axes.

The maths (all rotations as ``3x3`` matrices acting on column vectors)
----------------------------------------------------------------------
For a pose bone with rest matrix ``B`` (``bone.matrix_local``, armature space) and pose-basis
rotation ``P`` (from its F-curves), Blender poses ``M = M_parent (B_parent^-1 B) P``. The
bone's rotation *relative to its rest frame, in armature axes* is ``D = M B^T``; for a bone
whose parent is its SMPL-X parent, ``D_parent^T D = B P B^T``. With the object's world rotation
``R`` (uniform scale ``s``), ``C = axes.MODEL_FROM_BLENDER`` and ``K = rig.armature_to_model``,
the model-space global rotation of joint ``j`` is ``G_j = C R D_j K^T``, its model-space local
rotation is ``G_parent^T G_j`` (SMPL-X convention: world-aligned rest frames), the skeleton
offsets are ``u s K (head_j - head_parent)`` and the pelvis position is
``u C (t + s R head_pelvis)`` (``u``: scene unit scale, ``t``: object location). A ``root``
bone (e.g. the AMASS -90 degree X key), the object transform and the unit scale thus all end up
in the clip's global orientation and translation. Writing inverts the same relations, keying
pelvis ancestors (``root``) at rest so the new action alone determines the pose.

Limits: bone locations other than pelvis (and its ancestors), pose scale, constraints,
drivers, NLA strips and object-level animation are not read; the object's current world
transform is used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import bpy

from ..core import quaternion as Q
from ..core.axes import MODEL_FROM_BLENDER
from ..core.clip import Clip
from ..core.fk import forward_kinematics_arrays
from ..core.keys import EULER_ORDERS, axis_angle_to_quaternion, euler_to_quaternion, normalized_quaternions
from ..core.resample import resample_clip
from ..core.skeleton import JOINT_INDEX, JOINT_NAMES, NEUTRAL_OFFSETS, NUM_JOINTS, PARENTS, Skeleton
from . import compat
from .rig import RigError, RigInfo, detect_rig, object_scale_rotation, scene_fps, scene_of

_ROTATION_PROPS = {"QUATERNION": ("rotation_quaternion", 4), "AXIS_ANGLE": ("rotation_axis_angle", 4)}


# --------------------------------------------------------------------------------------
# Rest geometry of the bones that matter (pelvis ancestors + SMPL-X joints)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class _Chain:
    """Bones in evaluation order (parents first): pelvis ancestors, then SMPL-X joints.

    ``parent[i]``: index into this chain (-1: no parent); ``joint[i]``: SMPL-X index or -1;
    ``rest_rot (n,3,3)``/``rest_head (n,3)``: ``bone.matrix_local`` in armature space;
    ``local_rot``/``local_t``: rest relative to the parent (``B_parent^-1 B``)."""

    names: tuple
    parent: tuple
    joint: tuple
    rest_rot: np.ndarray
    rest_head: np.ndarray
    local_rot: np.ndarray
    local_t: np.ndarray

    @property
    def index(self) -> dict:
        return {n: i for i, n in enumerate(self.names)}


def _chain(obj, rig: RigInfo) -> _Chain:
    bones = obj.data.bones
    names = list(rig.pelvis_ancestors)
    joints = [-1] * len(names)
    for j, joint in enumerate(JOINT_NAMES):  # SMPL-X order has parents first
        if joint in rig.bone_names:
            names.append(rig.bone_names[joint])
            joints.append(j)
    pos = {n: i for i, n in enumerate(names)}
    n = len(names)
    parent = []
    rest = np.empty((n, 4, 4))
    for i, name in enumerate(names):
        b = bones[name]
        parent.append(pos[b.parent.name] if b.parent is not None else -1)
        rest[i] = np.array(b.matrix_local, dtype=np.float64)
    rest_rot = rest[:, :3, :3].copy()
    rest_head = rest[:, :3, 3].copy()
    local_rot = np.empty_like(rest_rot)
    local_t = np.empty_like(rest_head)
    for i, p in enumerate(parent):
        if p < 0:
            local_rot[i], local_t[i] = rest_rot[i], rest_head[i]
        else:
            local_rot[i] = rest_rot[p].T @ rest_rot[i]
            local_t[i] = rest_rot[p].T @ (rest_head[i] - rest_head[p])
    return _Chain(tuple(names), tuple(parent), tuple(joints), rest_rot, rest_head, local_rot, local_t)


def rig_skeleton(obj, rig: RigInfo | None = None) -> Skeleton:
    """The armature's rest pose as a :class:`Skeleton` (metres, model space).

    Joints the rig lacks (optional fingers/jaw) take the neutral skeleton's offsets."""
    rig = rig or detect_rig(obj)
    chain = _chain(obj, rig)
    idx = chain.index
    k = rig.armature_to_model * rig.unit_scale
    offsets = np.array(NEUTRAL_OFFSETS, dtype=np.float64)
    for joint, bone in rig.bone_names.items():
        j = JOINT_INDEX[joint]
        head = chain.rest_head[idx[bone]]
        if PARENTS[j] < 0:
            offsets[j] = k @ head
        else:
            offsets[j] = k @ (head - chain.rest_head[idx[rig.bone_names[JOINT_NAMES[PARENTS[j]]]]])
    return Skeleton(offsets, name=obj.name)


def _object_frame(obj, rig: RigInfo):
    """``(A = C R (3,3), s, t (3,), u)`` of the armature object (see module docstring)."""
    s, rot, t = object_scale_rotation(obj)
    return MODEL_FROM_BLENDER @ rot, s, t, rig.scene_unit_scale


# --------------------------------------------------------------------------------------
# Rotation conversions (Blender rotation modes <-> quaternions)
# --------------------------------------------------------------------------------------
# Blender rotation modes -> quaternions: bpy-free, in core.keys (re-exported here).
_normalized_quaternions = normalized_quaternions


def _quaternions_to_mode(q: np.ndarray, mats: np.ndarray, mode: str, reference=None) -> np.ndarray:
    """Per-frame rotations ``q (F,4)`` / ``mats (F,3,3)`` as values of Blender ``mode``
    (``(F,4)`` quaternion, ``(F,4)`` axis-angle or ``(F,3)`` Euler), continuous over time and, with
    ``reference`` (the channel values just before the first frame), continuous with those."""
    q = Q.make_continuous(q, axis=0)
    if reference is not None and mode in ("QUATERNION", "AXIS_ANGLE"):
        ref = np.asarray(reference, dtype=np.float64)
        if float(np.dot(q[0], ref if mode == "QUATERNION" else axis_angle_to_quaternion(ref))) < 0:
            q = -q
    elif q[0, 0] < 0:
        q = -q
    if mode == "QUATERNION":
        return q
    if mode == "AXIS_ANGLE":
        s = np.linalg.norm(q[:, 1:], axis=1)
        angle = 2.0 * np.arctan2(s, q[:, 0])
        axis = np.empty((len(q), 3))
        prev = np.array([0.0, 1.0, 0.0])
        if reference is not None and np.linalg.norm(reference[1:]) > 1e-9:
            prev = np.asarray(reference[1:], dtype=np.float64) / np.linalg.norm(reference[1:])
        for f in range(len(q)):  # keep the previous axis where the rotation vanishes
            if s[f] > 1e-9:
                prev = q[f, 1:] / s[f]
            axis[f] = prev
        return np.concatenate([angle[:, None], axis], axis=1)
    if mode in EULER_ORDERS:
        from mathutils import Euler, Matrix
        out = np.empty((len(mats), 3))
        prev = Euler(tuple(reference) if reference is not None else (0.0, 0.0, 0.0), mode)
        for f in range(len(mats)):
            prev = Matrix(mats[f].tolist()).to_euler(mode, prev)
            out[f] = prev
        return out
    raise RigError(f"Unsupported bone rotation mode {mode!r}")


# --------------------------------------------------------------------------------------
# F-curve sampling
# --------------------------------------------------------------------------------------
def _curve_map(action, obj) -> dict:
    """``{(data_path, index): fcurve}`` of the action's live (unmuted, non-empty) F-curves."""
    out = {}
    for fc in compat.action_fcurves(action, obj):
        if fc.mute or (len(fc.keyframe_points) == 0 and len(fc.modifiers) == 0):
            continue
        out[(fc.data_path, fc.array_index)] = fc
    return out


#: What read_action accepts: at most this many frames, F-curve values of at most this magnitude.
MAX_READ_FRAMES = 1_000_000
MAX_ABS_CHANNEL = 1e6

#: Above this many F-curve evaluations a read bakes the curves in C instead (see _bake_curves).
BAKE_THRESHOLD = 2000


def _key_values(fc, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(values (F,), todo)``: key values read in bulk for the ``frames`` that carry a key, and
    the indices of the frames that still need evaluating (all of them if the curve has
    modifiers or unsorted keys)."""
    out = np.zeros(len(frames))
    n = len(fc.keyframe_points)
    if n == 0 or len(fc.modifiers):
        return out, np.arange(len(frames))
    co = np.empty(2 * n, dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    x = co[0::2].astype(np.float64)
    y = co[1::2].astype(np.float64)
    if not np.all(np.diff(x) > 0):
        return out, np.arange(len(frames))
    idx = np.clip(np.searchsorted(x, frames), 0, n - 1)
    hit = x[idx] == frames
    out[hit] = y[idx[hit]]
    return out, np.nonzero(~hit)[0]


def _bake_curves(action, obj, keys: list, frames: np.ndarray) -> dict:
    """Blender's own evaluation of the F-curves ``keys`` at the contiguous integer ``frames``,
    in bulk: a temporary copy of the action has those curves converted to samples
    (``FCurve.convert_to_samples``, the same evaluation as ``fcurve.evaluate``, modifiers
    included), which are read with ``foreach_get``; the copy is removed again and the source
    action is not touched. Curves whose samples don't line up are left out (callers evaluate)."""
    first, last = int(frames[0]), int(frames[-1])
    wanted = set(keys)
    out = {}
    copy = action.copy()
    try:
        for fc in compat.action_fcurves(copy, obj, slot_identifier=compat.slot_identifier(action, obj)):
            key = (fc.data_path, fc.array_index)
            if key not in wanted:
                continue
            fc.convert_to_samples(first, last + 1)  # end is exclusive
            points = fc.sampled_points
            if len(points) != len(frames):
                continue
            co = np.empty(2 * len(points), dtype=np.float32)
            points.foreach_get("co", co)
            if np.array_equal(co[0::2], frames):
                out[key] = co[1::2].astype(np.float64)
    finally:
        bpy.data.actions.remove(copy)
    return out


def _sample_curves(action, obj, curves: dict, paths: set, frames: np.ndarray) -> dict:
    """``{(data_path, index): (F,) float64}`` for the live curves on ``paths`` at ``frames``.

    Frames with a key are read from the keys; the rest come from ``fcurve.evaluate`` or, when
    there are many (sparse keys), from :func:`_bake_curves` -- identical numbers either way."""
    values, pending = {}, []
    for key, fc in curves.items():
        if key[0] not in paths:
            continue
        vals, todo = _key_values(fc, frames)
        values[key] = vals
        if len(todo):
            pending.append((key, fc, todo))
    if sum(len(todo) for _, _, todo in pending) > BAKE_THRESHOLD:
        baked = _bake_curves(action, obj, [key for key, _, _ in pending], frames)
        values.update(baked)
        pending = [p for p in pending if p[0] not in baked]
    for key, fc, todo in pending:
        evaluate, vals = fc.evaluate, values[key]
        for k in todo:
            vals[k] = evaluate(float(frames[k]))
    return values


def _channels(sampled: dict, data_path: str, count: int, current, num_frames: int) -> np.ndarray:
    """``(F, count)`` values of a vector property: its sampled curves, or the pose bone's current
    value for channels without a curve (what Blender shows for unanimated channels)."""
    out = np.empty((num_frames, count))
    for i in range(count):
        v = sampled.get((data_path, i))
        out[:, i] = v if v is not None else float(current[i])
    return out


def _rotation_property(pose_bone) -> tuple[str, int]:
    """``(property name, channel count)`` of the rotation ``pose_bone`` uses."""
    mode = pose_bone.rotation_mode
    if mode in _ROTATION_PROPS:
        return _ROTATION_PROPS[mode]
    if mode in EULER_ORDERS:
        return "rotation_euler", 3
    raise RigError(f"Bone '{pose_bone.name}' has unsupported rotation mode {mode!r}")


def _read_rotation(pose_bone, sampled: dict, num_frames: int) -> np.ndarray:
    """``(F, 4)`` pose-basis rotation of ``pose_bone`` (wxyz), whatever its rotation mode."""
    prop, count = _rotation_property(pose_bone)
    v = _channels(sampled, compat.bone_data_path(pose_bone.name, prop), count,
                  getattr(pose_bone, prop), num_frames)
    mode = pose_bone.rotation_mode
    if mode == "QUATERNION":
        return _normalized_quaternions(v)
    if mode == "AXIS_ANGLE":
        return axis_angle_to_quaternion(v)
    return euler_to_quaternion(v, mode)


def _keyed_frame_range(action, curves: dict, chain: _Chain) -> tuple[int, int]:
    if getattr(action, "use_frame_range", False):
        return int(round(action.frame_start)), int(round(action.frame_end))
    wanted = {compat.bone_data_path(n, p) for n in chain.names
              for p in ("rotation_quaternion", "rotation_axis_angle", "rotation_euler", "location")}
    lo, hi = np.inf, -np.inf
    for (path, index), fc in curves.items():
        if path in wanted and len(fc.keyframe_points):
            co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
            fc.keyframe_points.foreach_get("co", co)
            if not np.isfinite(co[0::2]).all():
                raise RigError(f"Action '{action.name}': a keyframe of the F-curve {path}[{index}] sits at a "
                               "non-finite frame; delete that keyframe (Graph Editor) or pick another action")
            lo, hi = min(lo, float(co[0::2].min())), max(hi, float(co[0::2].max()))
    if not np.isfinite(lo):
        raise RigError(f"Action '{action.name}' has no keyframes on the SMPL-X bones; key the "
                       "bones' rotations (and pelvis location) or pick another action")
    return int(np.floor(lo + 1e-4)), int(np.ceil(hi - 1e-4))


def _source_interpolation(obj, rig: RigInfo) -> str:
    """The interpolation most keys of ``obj``'s assigned action use on the SMPL-X bones."""
    action = compat.assigned_action(obj)
    if action is None:
        return "LINEAR"
    owners = {compat.bone_data_path(b, "x")[:-2] for b in rig.bone_names.values()}  # 'pose.bones["b"]'
    items = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items
    names = {int(i.value): i.identifier for i in items}
    counts: dict[int, int] = {}
    for fc in compat.action_fcurves(action, obj):
        if fc.data_path.rsplit(".", 1)[0] not in owners:
            continue
        n = len(fc.keyframe_points)
        buf = np.empty(n, dtype=np.int32)
        fc.keyframe_points.foreach_get("interpolation", buf)
        for v, c in zip(*np.unique(buf, return_counts=True)):
            counts[int(v)] = counts.get(int(v), 0) + int(c)
    if not counts:
        return "LINEAR"
    return names[max(counts, key=counts.get)]


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------
def read_action(obj, action=None, frame_range: tuple[int, int] | None = None, *,
                rig: RigInfo | None = None) -> Clip:
    """The motion of SMPL-X armature ``obj`` under ``action`` as a :class:`Clip`.

    * ``action``: default the action assigned to ``obj``.
    * ``frame_range``: ``(first, last)`` frame numbers, inclusive; default the action's manual
      frame range if set, else its first to last key on the SMPL-X bones.
    Returns a clip at the scene's fps (``render.fps / fps_base``) with ``start_frame`` = the
    first frame, ``skeleton`` = the rig's own rest pose (:func:`rig_skeleton`), rotations in the
    SMPL-X convention and the pelvis world position in model space (metres, Y-up).
    Missing optional joints (fingers, jaw) get identity rotations."""
    rig = rig or detect_rig(obj)
    if action is None:
        action = compat.assigned_action(obj)
        if action is None:
            raise RigError(f"Armature '{obj.name}' has no action: assign one (Dope Sheet > Action "
                           "Editor) or pass action=")
    chain = _chain(obj, rig)
    curves = _curve_map(action, obj)
    first, last = frame_range if frame_range is not None else _keyed_frame_range(action, curves, chain)
    if last < first:
        raise ValueError(f"frame_range {first}..{last} is empty")
    if last - first + 1 > MAX_READ_FRAMES:
        raise RigError(f"Action '{action.name}' spans frames {first}..{last} ({last - first + 1:,} frames), more than "
                       f"{MAX_READ_FRAMES:,}: is there a stray keyframe far from the motion? Delete it, or set the "
                       "action's manual frame range (Action properties > Manual Frame Range)")
    frames = np.arange(int(first), int(last) + 1, dtype=np.float64)
    F, n = len(frames), len(chain.names)

    pose_bones = obj.pose.bones
    paths = set()
    for i, name in enumerate(chain.names):
        paths.add(compat.bone_data_path(name, _rotation_property(pose_bones[name])[0]))
        if chain.joint[i] <= 0:  # pelvis and its ancestors: their location matters
            paths.add(compat.bone_data_path(name, "location"))
    sampled = _sample_curves(action, obj, curves, paths, frames)
    for (data_path, index), vals in sampled.items():
        bad = ~np.isfinite(vals) | (np.abs(vals) > MAX_ABS_CHANNEL)
        if bad.any():
            k = int(np.argmax(bad))
            raise RigError(f"Action '{action.name}': the F-curve {data_path}[{index}] is {vals[k]:g} at frame "
                           f"{int(frames[k])} (non-finite or beyond {MAX_ABS_CHANNEL:g}); fix or delete that keyframe "
                           "in the Graph Editor")

    M = np.empty((F, n, 3, 3))
    T = np.empty((F, n, 3))
    for i, name in enumerate(chain.names):
        pb = pose_bones[name]
        basis = Q.to_matrix(_read_rotation(pb, sampled, F))
        p = chain.parent[i]
        moves = chain.joint[i] <= 0
        loc = (_channels(sampled, compat.bone_data_path(name, "location"), 3, pb.location, F)
               if moves else None)
        if p < 0:
            M[:, i] = chain.rest_rot[i] @ basis
            if moves:
                T[:, i] = chain.rest_head[i] + loc @ chain.rest_rot[i].T
        else:
            frame = M[:, p] @ chain.local_rot[i]
            M[:, i] = frame @ basis
            if moves:
                T[:, i] = T[:, p] + np.einsum("fab,fb->fa", M[:, p],
                                              chain.local_t[i] + loc @ chain.local_rot[i].T)

    A, s, t, u = _object_frame(obj, rig)
    K = rig.armature_to_model
    glob = np.tile(np.eye(3), (F, NUM_JOINTS, 1, 1))
    for i, j in enumerate(chain.joint):
        if j >= 0:
            glob[:, j] = A @ M[:, i] @ chain.rest_rot[i].T @ K.T
    # Missing optional joints inherit their parent's global rotation (identity local).
    for j in range(NUM_JOINTS):
        if JOINT_NAMES[j] not in rig.bone_names and PARENTS[j] >= 0:
            glob[:, j] = glob[:, PARENTS[j]]
    local = np.empty_like(glob)
    local[:, 0] = glob[:, 0]
    parents = np.array(PARENTS[1:])
    local[:, 1:] = np.swapaxes(glob[:, parents], -1, -2) @ glob[:, 1:]
    rotations = Q.make_continuous(Q.from_matrix(local), axis=0)

    pelvis = chain.index[rig.bone_names["pelvis"]]
    root = u * (t @ MODEL_FROM_BLENDER.T + s * T[:, pelvis] @ A.T)
    scene = scene_of(obj)
    try:
        return Clip(fps=scene_fps(scene), skeleton=rig_skeleton(obj, rig), rotations=rotations,
                    root_positions=root, start_frame=int(first),
                    meta={"source": "blender", "object": obj.name, "action": action.name,
                          "rig_variant": rig.variant})
    except ValueError as exc:  # non-finite rest pose, unkeyed pose values or object transform
        raise RigError(f"Armature '{obj.name}' with action '{action.name}' cannot be read: {exc} (check the rest "
                       "pose, the object's transform and the unkeyed pose values for nan/inf)") from exc


def _edit_channel(bone, prop, mode, quats, mats, source, ia, *, cm_per_unit=100.0):
    """An :class:`~.edit_keys.Channel` of an edit: frames before the range ``ia`` are the source's values, the
    rest converted to the bone's rotation ``mode`` continuing from the source's value at ``ia - 1``
    (``mode="location"``: ``quats`` are the locations)."""
    from .edit_keys import Channel
    if mode == "location":
        values = np.array(quats, dtype=np.float64)
        kind = "location"
    else:
        ref = None if source is None else source[max(ia - 1, 0)]
        values = np.empty((len(quats), 4 if mode in _ROTATION_PROPS else 3))
        values[ia:] = _quaternions_to_mode(quats[ia:], mats[ia:], mode, reference=ref)
        if ia:
            values[:ia] = source[:ia] if source is not None else _quaternions_to_mode(quats[:ia], mats[:ia], mode)
        kind = mode
    return Channel(bone=bone, prop=prop, kind=kind, values=values, source=source, cm_per_unit=cm_per_unit)


def key_bone_channels(writer, frames, channels, ipo: int) -> None:
    """New F-curves in ``writer`` (``compat.FCurveWriter``), keyed in bulk: ``channels`` of
    ``(bone, property, values (F, C))`` at ``frames (F,)``, one curve per component, interpolation ``ipo``."""
    frames = np.asarray(frames)
    co = np.empty(2 * len(frames), dtype=np.float32)
    co[0::2] = frames
    ipos = np.full(len(frames), ipo, dtype=np.int32)
    for bone, prop, values in channels:
        path = compat.bone_data_path(bone, prop)
        for c in range(values.shape[1]):
            fc = writer.new(path, c, bone)
            co[1::2] = values[:, c]
            points = fc.keyframe_points
            points.add(len(frames))
            points.foreach_set("co", co)
            points.foreach_set("interpolation", ipos)
            fc.update()


def write_action(obj, clip: Clip, name: str, *, assign: bool = True, interpolation: str = "LINEAR",
                 rig: RigInfo | None = None, keys=None, edit_range: tuple[int, int] | None = None,
                 source_action=None):
    """Key ``clip`` on armature ``obj`` as a NEW action called ``name`` (Blender may add a
    ``.001`` suffix) and return it; the source action is never modified.

    The clip is first resampled to the scene fps if its rate differs. Its values: each SMPL-X bone's
    rotation in the bone's own rotation mode (quaternion, Euler or axis-angle) and the pelvis location
    (bone-local, in the rig's units). The source action (``source_action``, default the assigned one)
    gets ``use_fake_user`` so it survives being unassigned; with ``assign`` the new action (and its slot
    on 4.4+) becomes the armature's action.

    * ``keys=None`` (a clip keyed from scratch): every frame ``clip.start_frame ..`` is keyed on every
      bone, pelvis ancestors such as ``root`` at rest; ``interpolation``: ``"LINEAR"`` (default),
      ``"CONSTANT"``, ``"BEZIER"``, or ``"SOURCE"`` (the interpolation most keys of the assigned action
      use on the SMPL-X bones; LINEAR if there is none).
    * ``keys=KeyReduction(...)`` (an edit of the source action; :mod:`.edit_keys`): only the bone
      channels the edit moved beyond the tolerance get keys, Bézier keys reduced to the tolerance inside
      ``edit_range`` (frame numbers, inclusive; ``None``: the whole clip), the source's own keys outside;
      every other F-curve of the source is copied, pelvis ancestors keep the source's motion. The
      :class:`~.edit_keys.KeyReport` is stored as ``action["motionrefit_keys"]``."""
    rig = rig or detect_rig(obj)
    if interpolation == "SOURCE":
        interpolation = _source_interpolation(obj, rig)
    ipo = compat.interpolation_value(interpolation)
    scene = scene_of(obj)
    fps = scene_fps(scene)
    if abs(clip.fps - fps) > 1e-6 * fps:
        clip = resample_clip(clip, fps)
    source = source_action if source_action is not None else compat.assigned_action(obj)
    chain = _chain(obj, rig)
    F, n = clip.num_frames, len(chain.names)
    frames = clip.frame_numbers.astype(np.float64)
    pose_bones = obj.pose.bones
    rot_paths = [compat.bone_data_path(b, _rotation_property(pose_bones[b])[0]) for b in chain.names]
    loc_paths = [compat.bone_data_path(b, "location") for b in chain.names]
    sampled = None
    if keys is not None and source is not None:
        sampled = _sample_curves(source, obj, _curve_map(source, obj), set(rot_paths) | set(loc_paths), frames)
    _, glob = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions)
    A, s, t, u = _object_frame(obj, rig)
    K = rig.armature_to_model
    # Pelvis head in armature space: invert root = u (C t + s A head).
    pelvis_target = ((clip.root_positions / u) - MODEL_FROM_BLENDER @ t) @ A / s

    M = np.empty((F, n, 3, 3))
    T = np.empty((F, n, 3))
    basis = np.empty((F, n, 3, 3))
    loc = np.zeros((F, n, 3))
    for i in range(n):
        p, j = chain.parent[i], chain.joint[i]
        parent_frame = chain.rest_rot[i] if p < 0 else M[:, p] @ chain.local_rot[i]
        if j < 0:  # pelvis ancestor (root): at rest, or as the source moves it
            if sampled is not None:
                pb = pose_bones[chain.names[i]]
                basis[:, i] = Q.to_matrix(_read_rotation(pb, sampled, F))
                loc[:, i] = _channels(sampled, loc_paths[i], 3, pb.location, F)
            else:
                basis[:, i] = np.eye(3)
            M[:, i] = parent_frame @ basis[:, i]
            T[:, i] = (chain.rest_head[i] + loc[:, i] @ chain.rest_rot[i].T) if p < 0 else \
                T[:, p] + np.einsum("fab,fb->fa", M[:, p], chain.local_t[i] + loc[:, i] @ chain.local_rot[i].T)
            continue
        M[:, i] = A.T @ glob[:, j] @ K @ chain.rest_rot[i]
        basis[:, i] = np.swapaxes(parent_frame, -1, -2) @ M[:, i]
        if j == 0:
            if p < 0:
                loc[:, i] = (pelvis_target - chain.rest_head[i]) @ chain.rest_rot[i]
            else:
                rel = np.einsum("fba,fb->fa", M[:, p], pelvis_target - T[:, p])
                loc[:, i] = (rel - chain.local_t[i]) @ chain.local_rot[i]
            T[:, i] = pelvis_target

    # All values first, so nothing is created if a conversion fails.
    quats = Q.from_matrix(basis)
    if keys is not None:
        from .edit_keys import write_edit_channels
        ia = 0 if edit_range is None else int(np.clip(edit_range[0] - clip.start_frame, 0, F - 1))
        edit_channels = []
        for i, bone in enumerate(chain.names):
            pb = pose_bones[bone]
            prop, count = _rotation_property(pb)
            src_rot = _channels(sampled, rot_paths[i], count, getattr(pb, prop), F) if sampled is not None else None
            edit_channels.append(_edit_channel(bone, prop, pb.rotation_mode, quats[:, i], basis[:, i], src_rot, ia))
            if chain.joint[i] <= 0:
                src_loc = _channels(sampled, loc_paths[i], 3, pb.location, F) if sampled is not None else None
                edit_channels.append(_edit_channel(bone, "location", "location", loc[:, i], None, src_loc, ia,
                                                   cm_per_unit=100.0 * s * u))
        if source is not None:
            source.use_fake_user = True
        writer = compat.FCurveWriter(name)
        curves = compat.action_fcurves(source, obj) if source is not None else []
        report = write_edit_channels(writer, curves, frames, edit_channels, edit_range=edit_range, reduction=keys)
        return finish_action(writer, obj, report, assign)

    channels = []
    for i, bone in enumerate(chain.names):
        mode = pose_bones[bone].rotation_mode
        prop = _rotation_property(pose_bones[bone])[0]
        channels.append((bone, prop, _quaternions_to_mode(quats[:, i], basis[:, i], mode)))
        if chain.joint[i] <= 0:
            channels.append((bone, "location", loc[:, i]))

    if source is not None:
        source.use_fake_user = True
    writer = compat.FCurveWriter(name)
    key_bone_channels(writer, clip.frame_numbers, channels, ipo)
    action = writer.action
    action.use_fake_user = True
    if assign:
        writer.assign(obj)
    return action


def finish_action(writer, obj, report, assign: bool):
    """The written action with its key report stored on it, kept (fake user), assigned to ``obj`` if asked."""
    action = writer.action
    action["motionrefit_keys"] = report.as_dict()
    action.use_fake_user = True
    if assign:
        writer.assign(obj)
    return action
