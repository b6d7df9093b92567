"""Dynamic time warping on pose features, to time-align two takes of the same content.

Pose features are per-frame keypoints with the frame's own pelvis position and heading removed,
so two takes compare by posture only (not by where or which way the body is). The alignment of
a style take onto a normal take is a fractional frame index into the style take for every
normal frame (monotone), so a normal window and its aligned style window correspond frame by
frame.
"""
from __future__ import annotations

import numpy as np

from motionrefit_addon.core.canonical import heading, yaw_matrix


def pose_features(kp: np.ndarray) -> np.ndarray:
    """``(F, 28, 3)`` world keypoints -> ``(F, 84)`` posture features (metres): each frame
    translated to its pelvis and rotated to face +Z."""
    kp = np.asarray(kp, dtype=np.float64)
    local = kp - kp[:, :1]
    rot = yaw_matrix(-heading(kp))  # (F, 3, 3)
    return np.einsum("fij,fkj->fki", rot, local).reshape(len(kp), -1)


def dtw_path(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Optimal DTW path between feature sequences ``a (n, D)`` and ``b (m, D)`` (Euclidean cost,
    steps (1,0), (0,1), (1,1)). Returns ``(path (L, 2) int [i, j] from (0,0) to (n-1, m-1),
    total cost)``.

    Each row of the accumulated cost is computed at once: with ``a_j = c_ij + min(D[i-1,j-1],
    D[i-1,j])`` and ``C = cumsum(c_i)``, ``D[i,j] = min_k<=j (a_k + C_j - C_k) = C_j + cummin(a - C)_j``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    n, m = len(a), len(b)
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    cost = np.sqrt(np.maximum(sq, 0.0))
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(n):
        c = cost[i]
        first = c + np.minimum(acc[i, :-1], acc[i, 1:])  # from (i-1, j-1) or (i-1, j)
        csum = np.cumsum(c)
        acc[i + 1, 1:] = csum + np.minimum.accumulate(first - csum)
    # backtrack
    path = [(n - 1, m - 1)]
    i, j = n, m
    while (i, j) != (1, 1):
        choices = ((acc[i - 1, j - 1], i - 1, j - 1), (acc[i - 1, j], i - 1, j), (acc[i, j - 1], i, j - 1))
        _, i, j = min(choices, key=lambda c: c[0])
        path.append((i - 1, j - 1))
    return np.array(path[::-1], dtype=np.int64), float(acc[n, m])


def align_onto(reference_kp: np.ndarray, other_kp: np.ndarray) -> np.ndarray:
    """For every frame of ``reference_kp (n, 28, 3)``, the fractional frame index ``(n,)`` of the
    matching moment in ``other_kp (m, 28, 3)`` (mean of the frames DTW pairs with it; monotone)."""
    path, _ = dtw_path(pose_features(reference_kp), pose_features(other_kp))
    n = len(reference_kp)
    sums = np.bincount(path[:, 0], weights=path[:, 1], minlength=n)
    counts = np.bincount(path[:, 0], minlength=n)
    warp = sums / counts
    return np.maximum.accumulate(warp)


def uniform_warp(n: int, m: int) -> np.ndarray:
    """The naive alternative to DTW: stretch ``m`` frames linearly over ``n``."""
    return np.linspace(0.0, m - 1, n)


def mean_pose_distance(reference_kp: np.ndarray, other_kp: np.ndarray, warp: np.ndarray) -> float:
    """Mean per-frame posture distance (metres, over the 84 features' Euclidean norm / 28 joints)
    between the reference and ``other`` sampled at ``warp`` (linear interpolation)."""
    fa = pose_features(reference_kp)
    fb = pose_features(other_kp)
    i0 = np.floor(warp).astype(int)
    i1 = np.minimum(i0 + 1, len(fb) - 1)
    w = (warp - i0)[:, None]
    fb_w = fb[i0] * (1 - w) + fb[i1] * w
    return float(np.linalg.norm((fa - fb_w).reshape(len(fa), -1, 3), axis=-1).mean())
