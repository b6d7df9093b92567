"""MotionCutMix's body-part blend ``BLD`` on local joint rotations, and batched keypoint FK.

The rule (paper, via the method notes §6):

* joints in the **hard** set take the target's local rotation,
* joints in the **soft** set take ``slerp(r_src, r_tgt, alpha)``,
* every other joint keeps the source's rotation,
* the **root** (pelvis orientation = joint 0's rotation, and the pelvis translation) comes from
  whichever motion supplies the lower body: the target when ``pelvis`` is in the hard set,
  otherwise the source. The pelvis may therefore not be *soft*.

Rotations are ``(..., J, 4)`` wxyz local quaternions on the SMPL-X tree (J = 55, or the 22 body
joints the keypoints depend on); root positions ``(..., 3)`` metres, Y-up. The result goes
through the core FK (:func:`motionrefit_addon.core.fk.forward_kinematics_arrays`) to the 28
keypoints.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.skeleton import (JOINT_INDEX, KEYPOINT_JOINTS, NUM_BODY_JOINTS,
                                             NUM_JOINTS, PARENTS, Skeleton)

PELVIS = 0


def joint_mask(joints: Iterable[str | int] | np.ndarray | None, num_joints: int = NUM_JOINTS) -> np.ndarray:
    """A ``(num_joints,)`` bool mask from SMPL-X joint names or indices (``None`` -> all False).

    A bool array is passed through (checked for length)."""
    if joints is None:
        return np.zeros(num_joints, dtype=bool)
    arr = np.asarray(joints) if not isinstance(joints, (set, frozenset)) else None
    if arr is not None and arr.dtype == bool:
        if arr.shape[-1] != num_joints:
            raise ValueError(f"joint mask has {arr.shape[-1]} entries, expected {num_joints}")
        return arr
    mask = np.zeros(num_joints, dtype=bool)
    for j in joints:
        if isinstance(j, str):
            if j not in JOINT_INDEX:
                raise KeyError(f"unknown SMPL-X joint name {j!r} (see skeleton.JOINT_NAMES)")
            j = JOINT_INDEX[j]
        if not 0 <= int(j) < num_joints:
            raise ValueError(f"joint index {j} outside 0..{num_joints - 1}")
        mask[int(j)] = True
    return mask


def blend_rotations(src_rot: np.ndarray, tgt_rot: np.ndarray, src_root: np.ndarray, tgt_root: np.ndarray,
                    hard: np.ndarray, soft: np.ndarray, alpha) -> tuple[np.ndarray, np.ndarray]:
    """Array form of BLD, vectorised over leading batch/frame axes.

    * ``src_rot``, ``tgt_rot``: ``(..., J, 4)`` local quaternions (same shape).
    * ``src_root``, ``tgt_root``: ``(..., 3)`` pelvis world positions (metres).
    * ``hard``, ``soft``: bool masks ``(J,)`` or broadcastable to ``(..., J)`` (e.g. ``(B, 1, J)``
      for per-sample masks over ``(B, F, J, 4)`` rotations); they must not overlap.
    * ``alpha``: soft weight in ``[0, 1]``; scalar or broadcastable to ``(..., J)``.

    Returns ``(rotations (..., J, 4), root (..., 3))``. Hard joints are *copies* of the target's
    values and untouched joints copies of the source's (bit for bit).
    """
    src_rot = np.asarray(src_rot)
    tgt_rot = np.asarray(tgt_rot)
    if src_rot.shape != tgt_rot.shape:
        raise ValueError(f"source and target rotations differ in shape: {src_rot.shape} vs {tgt_rot.shape}"
                         " (cut both to the same frames first)")
    hard = np.asarray(hard, dtype=bool)
    soft = np.asarray(soft, dtype=bool)
    if np.any(hard & soft):
        raise ValueError("a joint cannot be both hard and soft")
    if np.any(soft[..., PELVIS]):
        raise ValueError("the pelvis cannot be soft: the root comes from one motion (put it in the hard set or leave it out)")
    alpha = np.broadcast_to(np.asarray(alpha, dtype=np.float64), src_rot.shape[:-1])
    out = np.where(hard[..., None], tgt_rot, src_rot)
    where_soft = np.broadcast_to(soft, src_rot.shape[:-1])
    if where_soft.any():  # slerp only the soft entries
        out[where_soft] = Q.slerp(src_rot[where_soft], tgt_rot[where_soft], alpha[where_soft]).astype(out.dtype)
    root_from_target = hard[..., PELVIS]
    root_from_target = np.broadcast_to(root_from_target, np.asarray(src_root).shape[:-1])
    root = np.where(root_from_target[..., None], tgt_root, src_root)
    return out, root


def BLD(src: Clip, tgt: Clip, hard, soft, alpha: float) -> Clip:
    """MotionCutMix blend of two clips of equal length (see module docstring).

    ``hard``/``soft``: SMPL-X joint names, indices or ``(55,)`` bool masks. The result keeps the
    source's skeleton, fps and start frame; ``meta`` records both sources and the masks."""
    if src.num_frames != tgt.num_frames:
        raise ValueError(f"BLD needs clips of equal length, got {src.num_frames} and {tgt.num_frames} frames")
    hard_m, soft_m = joint_mask(hard), joint_mask(soft)
    rot, root = blend_rotations(src.rotations, tgt.rotations, src.root_positions, tgt.root_positions,
                                hard_m, soft_m, alpha)
    meta = {"blend_source": src.meta.get("id"), "blend_target": tgt.meta.get("id"),
            "hard": [int(j) for j in np.flatnonzero(hard_m)], "soft": [int(j) for j in np.flatnonzero(soft_m)],
            "alpha": float(alpha)}
    return src.with_(rotations=rot, root_positions=root, meta=meta)


# --------------------------------------------------------------------------------------
# Batched keypoints from body rotations (the 28 keypoints depend only on joints 0..21 and
# the rest offsets of the 6 extra keypoints in their parents' frames).
# --------------------------------------------------------------------------------------
_EXTRA = [(i, j, PARENTS[j]) for i, j in enumerate(KEYPOINT_JOINTS) if j >= NUM_BODY_JOINTS]


def _rotate_const(w, x, y, z, o):
    """Rotate the constant vector ``o (3,)`` by quaternions given as component arrays."""
    ox, oy, oz = float(o[0]), float(o[1]), float(o[2])
    tx = 2.0 * (y * oz - z * oy)
    ty = 2.0 * (z * ox - x * oz)
    tz = 2.0 * (x * oy - y * ox)
    return (ox + w * tx + (y * tz - z * ty), oy + w * ty + (z * tx - x * tz), oz + w * tz + (x * ty - y * tx))


def body_keypoints(skeleton: Skeleton, body_rot: np.ndarray, root: np.ndarray) -> np.ndarray:
    """The 28 keypoints ``(..., 28, 3)`` (metres, Y-up) from ``(..., >=22, 4)`` local rotations and
    ``(..., 3)`` pelvis positions, batched over all leading axes.

    Same result as :func:`motionrefit_addon.core.fk.keypoints` (tested to 1e-12), composed with
    quaternions held as contiguous component arrays over the flattened batch: several times faster
    than stacked 3x3 products for the sampler's batches of thousands of frames. The extra keypoints
    (eyes, index1/ring1 knuckles) hang off head and wrists with their rest offsets; their own
    rotations do not move them."""
    body_rot = np.asarray(body_rot, dtype=np.float64)
    lead = body_rot.shape[:-2]
    q = body_rot[..., :NUM_BODY_JOINTS, :].reshape(-1, NUM_BODY_JOINTS, 4)
    n = q.shape[0]
    comp = np.ascontiguousarray(q.transpose(1, 2, 0))  # (22, 4, n)
    comp /= np.sqrt((comp * comp).sum(axis=1, keepdims=True))
    out = np.empty((len(KEYPOINT_JOINTS), 3, n))
    r = np.asarray(root, dtype=np.float64).reshape(-1, 3)
    out[0] = r.T
    glob = [None] * NUM_BODY_JOINTS
    glob[0] = tuple(comp[0])
    off = skeleton.offsets
    for j in range(1, NUM_BODY_JOINTS):
        p = PARENTS[j]
        pw, px, py, pz = glob[p]
        dx, dy, dz = _rotate_const(pw, px, py, pz, off[j])
        out[j, 0] = out[p, 0] + dx
        out[j, 1] = out[p, 1] + dy
        out[j, 2] = out[p, 2] + dz
        bw, bx, by, bz = comp[j]
        glob[j] = (pw * bw - px * bx - py * by - pz * bz, pw * bx + px * bw + py * bz - pz * by,
                   pw * by - px * bz + py * bw + pz * bx, pw * bz + px * by - py * bx + pz * bw)
    for slot, j, parent in _EXTRA:
        dx, dy, dz = _rotate_const(*glob[parent], off[j])
        out[slot, 0] = out[parent, 0] + dx
        out[slot, 1] = out[parent, 1] + dy
        out[slot, 2] = out[parent, 2] + dz
    return out.transpose(2, 0, 1).reshape(lead + (len(KEYPOINT_JOINTS), 3))
