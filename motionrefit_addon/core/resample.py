"""Frame-rate resampling of clips (quaternion slerp) and keypoints (linear).

Times are measured from the first frame: frame ``i`` of a clip at ``fps`` is at ``i / fps``.
The resampled sequence covers ``[0, duration]`` with ``floor(duration * new_fps + 1e-6) + 1``
frames, so both ends coincide when the duration is a multiple of the new period.
"""
from __future__ import annotations

import numpy as np

from . import quaternion as Q
from .clip import Clip


def resampled_length(num_frames: int, fps: float, new_fps: float) -> int:
    duration = (num_frames - 1) / fps
    return int(np.floor(duration * new_fps + 1e-6)) + 1


def _sample_positions(num_frames: int, fps: float, new_fps: float, length: int | None):
    n = resampled_length(num_frames, fps, new_fps) if length is None else length
    t = np.arange(n) * (fps / new_fps)  # fractional source frame index
    t = np.clip(t, 0.0, num_frames - 1)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, num_frames - 1)
    return i0, i1, t - i0


def resample_keypoints(kp: np.ndarray, fps: float, new_fps: float, length: int | None = None) -> np.ndarray:
    """Linear resampling of ``(F, ...)`` arrays (keypoints, positions) from ``fps`` to ``new_fps``.

    ``length`` forces the output frame count (samples beyond the end repeat the last frame)."""
    kp = np.asarray(kp, dtype=np.float64)
    if fps == new_fps and (length is None or length == kp.shape[0]):
        return kp.copy()
    i0, i1, w = _sample_positions(kp.shape[0], fps, new_fps, length)
    w = w.reshape((-1,) + (1,) * (kp.ndim - 1))
    return kp[i0] * (1.0 - w) + kp[i1] * w


def resample_rotations(q: np.ndarray, fps: float, new_fps: float, length: int | None = None) -> np.ndarray:
    """Slerp resampling of ``(F, ..., 4)`` quaternion arrays."""
    q = Q.make_continuous(np.asarray(q, dtype=np.float64), axis=0)
    if fps == new_fps and (length is None or length == q.shape[0]):
        return q.copy()
    i0, i1, w = _sample_positions(q.shape[0], fps, new_fps, length)
    w = w.reshape((-1,) + (1,) * (q.ndim - 2))
    return Q.slerp(q[i0], q[i1], w)


def resample_clip(clip: Clip, new_fps: float, length: int | None = None) -> Clip:
    """The clip at ``new_fps`` (slerp for rotations, linear for the root)."""
    if clip.fps == new_fps and (length is None or length == clip.num_frames):
        return clip
    rot = resample_rotations(clip.rotations, clip.fps, new_fps, length)
    root = resample_keypoints(clip.root_positions, clip.fps, new_fps, length)
    start = int(round(clip.start_frame * new_fps / clip.fps))
    return clip.with_(fps=float(new_fps), rotations=rot, root_positions=root, start_frame=start)
