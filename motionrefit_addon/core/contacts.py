"""Foot-contact cleanup on keypoints: find planted feet and pin them so they do not slide.

Works on ``(F, 28, 3)`` world keypoints (metres, Y-up) at any frame rate, before the rotation
fit. For each foot joint (ankle = heel side, foot = toe ball) independently:

1. **Detect** contact frames: speed below ``speed_threshold`` (m/s) *and* height within
   ``height_threshold`` (m) of that joint's floor level (a low percentile of its own height over
   the clip, so a rig whose floor is not at y = 0 works). Runs shorter than ``min_frames`` are
   dropped; gaps of one frame inside a contact are closed.
2. **Pin**: during each contact run the joint is held at the run's mean position (horizontal and
   vertical); the displacement at the run's ends fades out with a cosine over ``blend_seconds``.
3. **Leg IK**: the knee keypoint is re-solved (two-bone IK in the leg's own bend plane) so that
   hip-knee-ankle keep their bone lengths with the pinned ankle; the toe keeps its distance to the
   ankle. The fit that follows then sees a consistent leg.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import JOINT_INDEX, Skeleton

_UP = 1
#: (hip, knee, ankle, foot) keypoint indices per side (keypoints 0..21 are SMPL-X joints 0..21).
LEGS = {
    "left": (JOINT_INDEX["left_hip"], JOINT_INDEX["left_knee"], JOINT_INDEX["left_ankle"], JOINT_INDEX["left_foot"]),
    "right": (JOINT_INDEX["right_hip"], JOINT_INDEX["right_knee"], JOINT_INDEX["right_ankle"], JOINT_INDEX["right_foot"]),
}


@dataclass(frozen=True)
class ContactSettings:
    speed_threshold: float = 0.25    #: m/s; a planted foot moves slower than this
    height_threshold: float = 0.05   #: m above the joint's floor level
    floor_percentile: float = 5.0    #: percentile of a joint's heights taken as its floor level
    min_frames_seconds: float = 0.1  #: shortest contact kept
    blend_seconds: float = 0.1       #: cosine ramp in/out of a pin


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index pairs of the True runs of a 1-D bool array."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def detect_contacts(points: np.ndarray, fps: float, settings: ContactSettings = ContactSettings()) -> np.ndarray:
    """Contact mask ``(F,)`` bool of one joint's trajectory ``points (F, 3)`` at ``fps``."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    if n < 3:
        return np.zeros(n, dtype=bool)
    vel = np.gradient(p, axis=0) * fps
    speed = np.linalg.norm(vel, axis=1)
    floor = np.percentile(p[:, _UP], settings.floor_percentile)
    mask = (speed < settings.speed_threshold) & (p[:, _UP] < floor + settings.height_threshold)
    # close single-frame gaps
    gaps = (~mask[1:-1]) & mask[:-2] & mask[2:]
    mask[1:-1] |= gaps
    min_len = max(2, int(round(settings.min_frames_seconds * fps)))
    out = np.zeros(n, dtype=bool)
    for a, b in _runs(mask):
        if b - a >= min_len:
            out[a:b] = True
    return out


def pin_corrections(points: np.ndarray, contact: np.ndarray, fps: float,
                    settings: ContactSettings = ContactSettings()) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame pin weight ``(F,)`` in [0, 1] and displacement ``(F, 3)`` that pins one joint.

    Inside a contact run the joint is moved to the run's mean position (weight 1). Around the run,
    the displacement at the run's first/last frame fades out with a cosine over ``blend_seconds``
    (the offset is carried, not the position, so a foot that is already moving fast is not dragged
    back). ``new = points + displacement``."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    weight = np.zeros(n)
    disp = np.zeros_like(p)
    ramp = max(1, int(round(settings.blend_seconds * fps)))
    fade = 0.5 * (1.0 + np.cos(np.pi * np.arange(1, ramp + 1) / (ramp + 1)))   # just below 1 .. just above 0
    for a, b in _runs(contact):
        pin = p[a:b].mean(axis=0)
        weight[a:b] = 1.0                      # runs are disjoint: a run always wins over a ramp
        disp[a:b] = pin - p[a:b]
        for idx, w, ref in ((np.arange(a - 1, a - ramp - 1, -1), fade, a), (np.arange(b, b + ramp), fade, b - 1)):
            ok = (idx >= 0) & (idx < n)
            idx, w = idx[ok], w[ok]
            better = w > weight[idx]           # never overrides a run (weight 1) or a stronger ramp
            weight[idx[better]] = w[better]
            disp[idx[better]] = w[better, None] * (pin - p[ref])
    return weight, disp


def _two_bone_knee(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """Knee positions ``(F, 3)`` with |hip-knee| = l1, |knee-ankle| = l2, bending in the plane of
    the given (old) knee; the ankle distance is clamped to what the leg can reach."""
    d = ankle - hip
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    reach = np.clip(dist, abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6)
    axis = d / np.maximum(dist, 1e-9)
    # bend direction: the old knee's offset from the hip-ankle line
    rel = knee - hip
    bend = rel - np.sum(rel * axis, axis=1, keepdims=True) * axis
    bn = np.linalg.norm(bend, axis=1, keepdims=True)
    fallback = np.tile(np.array([0.0, 0.0, 1.0]), (len(hip), 1))  # knees bend forward (+Z body)
    fallback = fallback - np.sum(fallback * axis, axis=1, keepdims=True) * axis
    fallback /= np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-9)
    bend = np.where(bn > 1e-6, bend / np.maximum(bn, 1e-12), fallback)
    a = (l1 ** 2 - l2 ** 2 + reach ** 2) / (2.0 * reach)  # along the axis from the hip
    h = np.sqrt(np.maximum(l1 ** 2 - a ** 2, 0.0))
    return hip + axis * a + bend * h


def clean_foot_contacts(keypoints: np.ndarray, fps: float, skeleton: Skeleton,
                        settings: ContactSettings = ContactSettings(),
                        frame_mask: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Pin planted feet of ``keypoints (F, 28, 3)`` (world, metres, Y-up) at ``fps``.

    ``frame_mask (F,)`` bool limits the change to those frames (pins still blend to zero at the
    mask's edges). Returns ``(cleaned keypoints (F, 28, 3), info)`` where ``info`` holds the
    contact masks per joint and the largest pin correction in metres."""
    kp = np.array(keypoints, dtype=np.float64)
    n = kp.shape[0]
    info: dict = {"contacts": {}, "max_correction_m": 0.0}
    if n < 3:
        return kp, info
    lengths = skeleton.bone_lengths
    limit = np.ones(n) if frame_mask is None else _soft_mask(np.asarray(frame_mask, bool), fps, settings)
    for side, (hip, knee, ankle, foot) in LEGS.items():
        old_knee = kp[:, knee].copy()
        old_ankle = kp[:, ankle].copy()
        old_foot = kp[:, foot].copy()
        new, weights = {}, []
        for j, old in ((ankle, old_ankle), (foot, old_foot)):
            contact = detect_contacts(old, fps, settings)
            info["contacts"][f"{side}_{'ankle' if j == ankle else 'foot'}"] = contact
            w, disp = pin_corrections(old, contact, fps, settings)
            weights.append(w * limit)
            new[j] = old + limit[:, None] * disp
        active = (weights[0] > 0) | (weights[1] > 0)
        if not active.any():
            continue
        # toe keeps its distance to the (new) ankle
        toe_dir = new[foot] - new[ankle]
        toe_len = np.linalg.norm(old_foot - old_ankle, axis=1, keepdims=True)
        new[foot] = new[ankle] + toe_dir / np.maximum(np.linalg.norm(toe_dir, axis=1, keepdims=True), 1e-9) * toe_len
        knee_new = _two_bone_knee(kp[:, hip], kp[:, knee], new[ankle], float(lengths[knee]), float(lengths[ankle]))
        # the ankle the leg actually reaches (clamped to its length), so the chain stays exact
        shin = new[ankle] - knee_new
        reach_ankle = knee_new + shin / np.maximum(np.linalg.norm(shin, axis=1, keepdims=True), 1e-9) * lengths[ankle]
        kp[active, knee] = knee_new[active]
        kp[active, ankle] = reach_ankle[active]
        kp[active, foot] = (new[foot] + (reach_ankle - new[ankle]))[active]
        shift = np.linalg.norm(kp[active][:, [knee, ankle, foot]] - np.stack(
            [old_knee[active], old_ankle[active], old_foot[active]], axis=1), axis=-1)
        info["max_correction_m"] = max(info["max_correction_m"], float(shift.max()))
    return kp, info


def _soft_mask(mask: np.ndarray, fps: float, settings: ContactSettings) -> np.ndarray:
    """``mask (F,)`` bool -> float weights that fall to zero (cosine) inside the mask's edges."""
    out = np.zeros(mask.shape[0])
    ramp = max(1, int(round(settings.blend_seconds * fps)))
    for a, b in _runs(mask):
        idx = np.arange(a, b)
        d = np.minimum(idx - a + 1, b - idx)  # 1 at the edge frames
        out[a:b] = np.where(d > ramp, 1.0, 0.5 * (1.0 - np.cos(np.pi * d / (ramp + 1))))
    return out


def foot_skating_m(keypoints: np.ndarray, fps: float, settings: ContactSettings = ContactSettings()) -> float:
    """Mean horizontal foot displacement per second (m/s) over detected contact frames: a
    skating measure (0 for perfectly planted feet)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    total, count = 0.0, 0
    for _, (_, _, ankle, foot) in LEGS.items():
        for j in (ankle, foot):
            c = detect_contacts(kp[:, j], fps, settings)
            both = c[1:] & c[:-1]
            if both.any():
                step = np.linalg.norm(np.delete(kp[1:, j] - kp[:-1, j], _UP, axis=1), axis=1)
                total += float(step[both].sum()) * fps
                count += int(both.sum())
    return total / count if count else 0.0
