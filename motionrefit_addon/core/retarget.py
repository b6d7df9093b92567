"""Retargeting between any humanoid rig and a :class:`~.clip.Clip` on the SMPL-X tree (bpy-free).

A rig's motion is a :class:`RigMotion`: its bones (names, parents, rest transforms relative to the
parent) and, per frame, each bone's pose basis (rotation and location), exactly Blender's pose
model ``M_bone = M_parent @ L_rest @ P_basis`` (a BVH joint is the same with ``L_rest`` = its
OFFSET). Which bone plays which SMPL-X joint comes from a :class:`~.rigmap.RigMatch`.

**In** (:func:`rig_to_clip`):

1. World transforms by FK, in model space (``to_model``, ``scale``, ``origin``: the armature's
   axes, metres per unit and placement), so the rig's own rest frames, rolls and units never
   matter: only bone heads and world rotations are used.
2. The 28 MotionReFit keypoints: the mapped bones' heads (spine2 half-way between spine1 and
   spine3 if the rig has none; extra bones between mapped ones are simply skipped, i.e. folded
   in), the eyes in the head's frame and the knuckles from the rig's index/ring bones or, without
   fingers, in the hand's frame. Head and hand frames are the bones' world rotations times a
   constant calibrated on the rest pose (up = neck->head, left = the collars' axis, hand axis =
   elbow->wrist); a rest pose that is not a standing T/A-pose (e.g. the Bandai zero pose) gives
   its hand frames in the rig map (``rest_hand_frames``).
3. A skeleton with the rig's proportions in the SMPL-X T-pose: bone lengths are the rig's; the
   pelvis and chest children keep the rig's rigid layout (hips/spine around the pelvis,
   neck/collars around the chest), expressed in the frames the fit uses; so T- and A-pose rigs
   alike end up on a T-pose skeleton.
4. :func:`~.fit.fit_rotations` of the keypoints onto that skeleton: the clip's joints are where
   the rig's joints are (exactly, up to folded bones bending).

The :class:`Retarget` returned alongside keeps, per mapped bone and frame, the rotation ``D``
between the clip joint's world frame ``G`` and the bone's world rotation ``W`` (``W = G D``).

**Out** (:func:`clip_to_rig`): each mapped bone's world rotation becomes ``G' D`` for the edited
clip's ``G'``, the pelvis bone's head goes to the clip's root, and pose bases are solved down
the hierarchy; every other bone (fingers, face, twist, props, folded spine bones, a ``root``
bone above the pelvis) keeps its own basis, so it keeps its source animation. With no edit,
``G' = G`` and the source comes back (to float precision; bones whose result equals the source
within 1e-9 get the source values themselves). Because ``D`` maps the rig's bone offsets onto
the clip's, the edited joint positions are reproduced on the rig.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .clip import Clip
from .fit import fit_rotations
from .fk import forward_kinematics_arrays
from .rigmap import RigMapError, RigMatch
from .skeleton import JOINT_INDEX, JOINT_NAMES, KEYPOINT_JOINTS, NEUTRAL_OFFSETS, NUM_JOINTS, PARENTS, Skeleton

__all__ = ["RigMotion", "Retarget", "rig_to_clip", "clip_to_rig", "world_transforms", "RetargetError",
           "mapped_heads"]

_SLOT = {j: k for k, j in enumerate(KEYPOINT_JOINTS)}
_ANKLE_HEIGHT = 0.075
_UNCHANGED = 1e-9


class RetargetError(RigMapError):
    """The rig cannot be retargeted (degenerate rest pose, zero-length bones, ...)."""


@dataclass(frozen=True, eq=False)
class RigMotion:
    """A rig's bones and motion (see the module docstring).

    * ``names``/``parents``: bones, parents first (-1: no parent);
    * ``rest_local (B, 4, 4)``: rest transform relative to the parent's rest (armature space
      for a root bone): Blender's ``parent.matrix_local^-1 @ bone.matrix_local``;
    * ``basis_rot (F, B, 3, 3)``, ``basis_loc (F, B, 3)``: pose basis per frame;
    * ``to_model (3, 3)`` rotation armature axes -> model axes, ``scale`` metres per armature
      unit, ``origin (3,)`` model-space position (metres) of the armature origin;
    * ``fps``, ``start_frame``, ``meta``."""

    names: tuple
    parents: tuple
    rest_local: np.ndarray
    basis_rot: np.ndarray
    basis_loc: np.ndarray
    to_model: np.ndarray
    scale: float
    origin: np.ndarray
    fps: float
    start_frame: int = 0
    meta: dict | None = None

    @property
    def num_frames(self) -> int:
        return int(self.basis_rot.shape[0])

    def index(self, name: str) -> int:
        return self.names.index(name)

    def parent_map(self) -> dict:
        return {n: (self.names[p] if p >= 0 else None) for n, p in zip(self.names, self.parents)}

    def rest_world(self) -> np.ndarray:
        """``(B, 4, 4)`` rest transforms in armature space."""
        out = np.empty((len(self.names), 4, 4))
        for b, p in enumerate(self.parents):
            out[b] = self.rest_local[b] if p < 0 else out[p] @ self.rest_local[b]
        return out


def world_transforms(rest_local: np.ndarray, parents, basis_rot: np.ndarray,
                     basis_loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotations (F, B, 3, 3), heads (F, B, 3))`` in armature space: FK of the pose bases."""
    F, B = basis_rot.shape[:2]
    rot = np.empty((F, B, 3, 3))
    pos = np.empty((F, B, 3))
    for b, p in enumerate(parents):
        lr, lt = rest_local[b, :3, :3], rest_local[b, :3, 3]
        if p < 0:
            frame_r, frame_t = np.broadcast_to(lr, (F, 3, 3)), np.broadcast_to(lt, (F, 3))
        else:
            frame_r = rot[:, p] @ lr
            frame_t = pos[:, p] + np.einsum("fab,b->fa", rot[:, p], lt)
        rot[:, b] = frame_r @ basis_rot[:, b]
        pos[:, b] = frame_t + np.einsum("fab,fb->fa", frame_r, basis_loc[:, b])
    return rot, pos


def _unit(v, what: str) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise RetargetError(f"degenerate rest pose: {what} has zero length")
    return np.asarray(v, dtype=np.float64) / n


def _frame(primary_up, left, *, up_first: bool = True) -> np.ndarray:
    """Columns (left, up, forward) from an up and a left vector (the first one kept exactly)."""
    if up_first:
        up = _unit(primary_up, "up axis")
        lf = left - np.dot(left, up) * up
        lf = _unit(lf, "left axis (it is parallel to up)")
    else:
        lf = _unit(left, "left axis")
        up = primary_up - np.dot(primary_up, lf) * lf
        up = _unit(up, "up axis (it is parallel to left)")
    return np.stack([lf, up, np.cross(lf, up)], axis=1)


@dataclass(frozen=True, eq=False)
class Retarget:
    """What :func:`clip_to_rig` needs to put an (edited) clip back on the rig."""

    motion: RigMotion
    match: RigMatch
    joints: tuple            # SMPL-X joint indices written back (mapped body joints)
    bones: tuple             # their bone indices in ``motion``
    offsets: np.ndarray      # D: (F, n, 3, 3), W_bone = G_joint @ D
    pelvis_bone: int
    clip: Clip               # the clip the rig was read as

    @property
    def mapped_bones(self) -> tuple:
        return tuple(self.motion.names[b] for b in self.bones)


def rig_to_clip(motion: RigMotion, match: RigMatch, *, fit_iterations: int = 8) -> tuple[Clip, Retarget]:
    """The rig's motion as a Clip on the SMPL-X tree with the rig's proportions (module docstring)."""
    match.require_complete(f"rig {motion.meta.get('name', '') if motion.meta else ''}".strip())
    idx = {j: motion.index(b) for j, b in match.bones.items()}
    F = motion.num_frames
    rot_a, pos_a = world_transforms(motion.rest_local, motion.parents, motion.basis_rot, motion.basis_loc)
    K, s, o = np.asarray(motion.to_model, dtype=np.float64), float(motion.scale), np.asarray(motion.origin)
    W = K @ rot_a                                            # (F, B, 3, 3) model axes
    P = o + s * pos_a @ K.T                                  # (F, B, 3) metres
    rest = motion.rest_world()
    W0 = K @ rest[:, :3, :3]
    H0 = s * rest[:, :3, 3] @ K.T

    def h0(joint):
        return H0[idx[joint]]

    if "spine2" in idx:
        s2_rest = h0("spine2")
    else:
        s2_rest = 0.5 * (h0("spine1") + h0("spine3"))
    P0 = _frame(h0("spine1") - 0.5 * (h0("left_hip") + h0("right_hip")), h0("left_hip") - h0("right_hip"),
                up_first=False)
    C0 = _frame(h0("neck") - h0("spine3"), h0("left_collar") - h0("right_collar"))
    head0 = _frame(h0("head") - h0("neck"), C0[:, 0])
    hand0 = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        wrist = f"{side}_wrist"
        given = match.rig_map.rest_hand_frames.get(wrist)
        if given is not None:
            hand0[side] = C0 @ np.array(given, dtype=np.float64)
        else:
            x = sign * _unit(h0(wrist) - h0(f"{side}_elbow"), f"{side} forearm")
            z = C0[:, 2] - np.dot(C0[:, 2], x) * x
            z = _unit(z, f"{side} hand (forearm points forward)")
            hand0[side] = np.stack([x, np.cross(z, x), z], axis=1)

    # --- skeleton in the SMPL-X T-pose with the rig's lengths -----------------------------
    off = np.array(NEUTRAL_OFFSETS, dtype=np.float64)

    def length(a, b, pa=None, pb=None):
        va = h0(a) if pa is None else pa
        vb = h0(b) if pb is None else pb
        n = float(np.linalg.norm(vb - va))
        if n < 1e-6:
            raise RetargetError(f"bones for {a} and {b} start at the same point in the rest pose")
        return n

    for j in ("left_hip", "right_hip", "spine1"):
        off[JOINT_INDEX[j]] = P0.T @ (h0(j) - h0("pelvis"))
    off[JOINT_INDEX["spine2"]] = (0.0, length("spine1", "spine2", pb=s2_rest), 0.0)
    off[JOINT_INDEX["spine3"]] = (0.0, length("spine2", "spine3", pa=s2_rest), 0.0)
    for j in ("neck", "left_collar", "right_collar"):
        off[JOINT_INDEX[j]] = C0.T @ (h0(j) - h0("spine3"))
    off[JOINT_INDEX["head"]] = (0.0, length("neck", "head"), 0.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        off[JOINT_INDEX[f"{side}_knee"]] = (0.0, -length(f"{side}_hip", f"{side}_knee"), 0.0)
        off[JOINT_INDEX[f"{side}_ankle"]] = (0.0, -length(f"{side}_knee", f"{side}_ankle"), 0.0)
        foot = NEUTRAL_OFFSETS[JOINT_INDEX[f"{side}_foot"]]
        off[JOINT_INDEX[f"{side}_foot"]] = foot / np.linalg.norm(foot) * length(f"{side}_ankle", f"{side}_foot")
        for a, b in (("collar", "shoulder"), ("shoulder", "elbow"), ("elbow", "wrist")):
            off[JOINT_INDEX[f"{side}_{b}"]] = (sign * length(f"{side}_{a}", f"{side}_{b}"), 0.0, 0.0)
        for finger in ("index1", "ring1"):
            j = f"{side}_{finger}"
            if j in idx:
                off[JOINT_INDEX[j]] = hand0[side].T @ (h0(j) - h0(f"{side}_wrist"))
    rest_pos = Skeleton(np.vstack([np.zeros(3), off[1:]])).rest_positions()
    ground = min(rest_pos[JOINT_INDEX["left_ankle"], 1], rest_pos[JOINT_INDEX["right_ankle"], 1])
    off[0] = (0.0, _ANKLE_HEIGHT - ground, 0.0)
    name = (motion.meta or {}).get("name", match.family)
    skeleton = Skeleton(off, name=f"{name} ({match.family})")

    # --- keypoints ------------------------------------------------------------------------
    kp = np.empty((F, len(KEYPOINT_JOINTS), 3))
    for j in range(22):
        joint = JOINT_NAMES[j]
        if joint in idx:
            kp[:, _SLOT[j]] = P[:, idx[joint]]
    if "spine2" not in idx:
        kp[:, _SLOT[JOINT_INDEX["spine2"]]] = 0.5 * (P[:, idx["spine1"]] + P[:, idx["spine3"]])
    hb = idx["head"]
    head_t = W[:, hb] @ (W0[hb].T @ head0)
    for eye in ("left_eye_smplhf", "right_eye_smplhf"):
        j = JOINT_INDEX[eye]
        kp[:, _SLOT[j]] = P[:, hb] + head_t @ off[j]
    for side in ("left", "right"):
        wb = idx[f"{side}_wrist"]
        hand_t = W[:, wb] @ (W0[wb].T @ hand0[side])
        for finger in ("index1", "ring1"):
            j = JOINT_INDEX[f"{side}_{finger}"]
            if f"{side}_{finger}" in idx:
                kp[:, _SLOT[j]] = P[:, idx[f"{side}_{finger}"]]
            else:
                kp[:, _SLOT[j]] = P[:, wb] + hand_t @ off[j]

    meta = dict(motion.meta or {})
    meta.update({"rig_family": match.family, "rig_prefix": match.prefix})
    clip = fit_rotations(kp, skeleton, iterations=fit_iterations, fps=motion.fps,
                         start_frame=motion.start_frame)
    clip = clip.with_(meta=meta)
    _, G = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions, joints=22)
    joints = tuple(j for j in range(22) if JOINT_NAMES[j] in idx)
    bones = tuple(idx[JOINT_NAMES[j]] for j in joints)
    D = np.swapaxes(G[:, list(joints)], -1, -2) @ W[:, list(bones)]
    return clip, Retarget(motion, match, joints, bones, D, idx["pelvis"], clip)


#: single-child chains whose bone is aimed at its child's position on write-back: (joint, child);
#: without a spine2 bone, spine1 aims at spine3.
_AIM = (("spine1", "spine2"), ("spine2", "spine3"), ("neck", "head"),
        ("left_hip", "left_knee"), ("right_hip", "right_knee"), ("left_knee", "left_ankle"),
        ("right_knee", "right_ankle"), ("left_ankle", "left_foot"), ("right_ankle", "right_foot"),
        ("left_collar", "left_shoulder"), ("right_collar", "right_shoulder"),
        ("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow"),
        ("left_elbow", "left_wrist"), ("right_elbow", "right_wrist"))


def _between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(F, 3, 3)`` minimal rotations taking directions ``u`` to ``v`` (both ``(F, 3)``)."""
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    axis = np.cross(u, v)
    c = np.sum(u * v, axis=-1)
    k = np.zeros(u.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    scale = np.where(c > -0.999999, 1.0 / np.maximum(1.0 + c, 1e-12), 0.0)[..., None, None]
    return np.eye(3) + k + k @ k * scale


def clip_to_rig(state: Retarget, clip: Clip) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rig's pose bases for ``clip`` (the clip :func:`rig_to_clip` returned, possibly edited;
    same frames): ``(basis_rot (F, B, 3, 3), basis_loc (F, B, 3), changed (B,) bool)``.
    Bones with ``changed`` False have exactly the source's bases.

    Each mapped bone gets the world rotation ``G' D``; then, along the limbs and the spine, each
    bone is swung (minimal rotation) so that its child joint lies in the direction the clip puts
    it -- this only matters where the rig has extra (folded) bones between two mapped ones, or no
    spine2 bone, which the clip's joints can bend about but the rig cannot."""
    motion = state.motion
    F = motion.num_frames
    if clip.num_frames != F:
        raise RetargetError(f"the clip has {clip.num_frames} frames but the rig motion {F}; an edit keeps "
                            "the frame count, so retarget the clip read from this rig")
    pos_c, G = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions, joints=22)
    K, s, o = np.asarray(motion.to_model, dtype=np.float64), float(motion.scale), np.asarray(motion.origin)
    target = {b: K.T @ (G[:, j] @ state.offsets[:, k]) for k, (j, b) in enumerate(zip(state.joints, state.bones))}
    pelvis_target = ((clip.root_positions - o) / s) @ K
    joint_pos = (pos_c - o) / s @ K  # (F, 22, 3) armature space
    bones = state.match.bones
    B = len(motion.names)

    def solve():
        basis_rot = np.array(motion.basis_rot, dtype=np.float64, copy=True)
        basis_loc = np.array(motion.basis_loc, dtype=np.float64, copy=True)
        changed = np.zeros(B, dtype=bool)
        rot = np.empty((F, B, 3, 3))
        pos = np.empty((F, B, 3))
        for b, p in enumerate(motion.parents):
            lr, lt = motion.rest_local[b, :3, :3], motion.rest_local[b, :3, 3]
            if p < 0:
                frame_r, frame_t = np.broadcast_to(lr, (F, 3, 3)), np.broadcast_to(lt, (F, 3))
            else:
                frame_r = rot[:, p] @ lr
                frame_t = pos[:, p] + np.einsum("fab,b->fa", rot[:, p], lt)
            if b in target:
                new = np.swapaxes(frame_r, -1, -2) @ target[b]
                if np.max(np.abs(new - basis_rot[:, b])) > _UNCHANGED:
                    basis_rot[:, b] = new
                    changed[b] = True
            if b == state.pelvis_bone:
                new = np.einsum("fba,fb->fa", frame_r, pelvis_target - frame_t)
                if np.max(np.abs(new - basis_loc[:, b])) > _UNCHANGED * max(1.0, 1.0 / s):
                    basis_loc[:, b] = new
                    changed[b] = True
            rot[:, b] = frame_r @ basis_rot[:, b]
            pos[:, b] = frame_t + np.einsum("fab,fb->fa", frame_r, basis_loc[:, b])
        return basis_rot, basis_loc, changed, pos

    for joint, child in _AIM:
        if joint == "spine1" and "spine2" not in bones:
            child = "spine3"
        if joint not in bones or child not in bones:
            continue
        b, c = motion.index(bones[joint]), motion.index(bones[child])
        pos = solve()[3]
        have = pos[:, c] - pos[:, b]
        want = joint_pos[:, JOINT_INDEX[child]] - joint_pos[:, JOINT_INDEX[joint]]
        delta = _between(have, want)
        if np.max(np.abs(delta - np.eye(3))) > 1e-12:
            target[b] = delta @ target[b]
    basis_rot, basis_loc, changed, _ = solve()
    return basis_rot, basis_loc, changed


def mapped_heads(state: Retarget, clip: Clip) -> np.ndarray:
    """``(F, n, 3)``: where ``clip`` puts the head of each mapped bone (``state.bones`` order), in the
    rig's armature space and units -- the clip's joint positions, which :func:`rig_to_clip` placed on
    the bone heads. A control rig whose mapped bones do not hang under each other (Rigify's ``ORG-spine.003``
    sits under its tweak and FK chain, not under ``ORG-spine.002``) needs these: FK of
    :func:`clip_to_rig`'s bases places such a bone through the unmapped chain's source pose."""
    motion = state.motion
    pos_c, _ = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions, joints=22)
    K, s, o = np.asarray(motion.to_model, dtype=np.float64), float(motion.scale), np.asarray(motion.origin)
    return ((pos_c[:, list(state.joints)] - o) / s) @ K
