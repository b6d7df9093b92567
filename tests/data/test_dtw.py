"""DTW time alignment on a real style pair."""
from __future__ import annotations

import numpy as np

from models.data.dtw import align_onto, dtw_path, mean_pose_distance, uniform_warp
from motionrefit_addon.core.fk import keypoints
from motionrefit_addon.core.resample import resample_clip


def _kp10(clip):
    return keypoints(resample_clip(clip, 10.0))


def test_dtw_improves_pose_distance_on_a_real_pair(clip_by_id):
    normal = _kp10(clip_by_id["dataset-2_walk_normal_001"])
    old = _kp10(clip_by_id["dataset-2_walk_elderly_001"])
    warp = align_onto(normal, old)
    assert warp.shape == (len(normal),) and np.all(np.diff(warp) >= 0)
    assert warp[0] >= 0 and warp[-1] <= len(old) - 1
    aligned = mean_pose_distance(normal, old, warp)
    naive = mean_pose_distance(normal, old, uniform_warp(len(normal), len(old)))
    assert aligned < 0.85 * naive, (aligned, naive)


def test_dtw_recovers_a_known_time_warp(clip_by_id):
    kp = _kp10(clip_by_id["dataset-2_wave-right-hand_normal_001"])
    n = len(kp)
    slow = np.clip(np.round(np.linspace(0, n - 1, int(n * 1.5))).astype(int), 0, n - 1)
    warp = align_onto(kp[slow], kp)  # frame i of the slowed copy is original frame slow[i]
    assert np.mean(np.abs(warp - slow)) < 1.0


def test_dtw_path_is_a_monotone_connected_path():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(12, 4)), rng.normal(size=(9, 4))
    path, cost = dtw_path(a, b)
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (11, 8)
    steps = np.diff(path, axis=0)
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(1) >= 1)
    assert cost <= np.linalg.norm(a[:9] - b, axis=1).sum() + np.linalg.norm(a[9:] - b[-1], axis=1).sum() + 1e-9


def test_row_scan_matches_the_textbook_recurrence():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(15, 3)), rng.normal(size=(11, 3))
    cost = np.linalg.norm(a[:, None] - b[None], axis=-1)
    acc = np.full((16, 12), np.inf)
    acc[0, 0] = 0
    for i in range(15):
        for j in range(11):
            acc[i + 1, j + 1] = cost[i, j] + min(acc[i, j], acc[i, j + 1], acc[i + 1, j])
    path, total = dtw_path(a, b)
    assert np.isclose(total, acc[15, 11])
    assert np.isclose(cost[path[:, 0], path[:, 1]].sum(), total)
