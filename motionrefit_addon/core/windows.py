"""Auto-regressive windowing at the model rate: 16-frame windows with a 2-frame overlap.

Window ``k`` covers model frames ``[k*STRIDE, k*STRIDE + WINDOW)``; its first ``CONTEXT``
frames are the previous window's last two (kept clean), so each window adds ``STRIDE``
new frames. A sequence shorter than the windows' total span is padded by holding its
last frame; the padding is dropped when merging.
"""
from __future__ import annotations

import numpy as np

WINDOW = 16
CONTEXT = 2
STRIDE = WINDOW - CONTEXT  # 14


def num_windows(num_frames: int) -> int:
    """Windows needed to cover ``num_frames`` model-rate frames (at least one full window)."""
    if num_frames < WINDOW:
        raise ValueError(f"need at least {WINDOW} frames at the model rate, got {num_frames}")
    return 1 + int(np.ceil((num_frames - WINDOW) / STRIDE))


def window_starts(num_frames: int) -> list[int]:
    return [k * STRIDE for k in range(num_windows(num_frames))]


def padded_length(num_frames: int) -> int:
    return WINDOW + STRIDE * (num_windows(num_frames) - 1)


def pad_to_windows(seq: np.ndarray) -> np.ndarray:
    """Hold the last frame of ``(F, ...)`` until it spans whole windows."""
    n = padded_length(seq.shape[0])
    if n == seq.shape[0]:
        return np.asarray(seq)
    tail = np.repeat(seq[-1:], n - seq.shape[0], axis=0)
    return np.concatenate([seq, tail], axis=0)


def progress_indicators(num: int) -> np.ndarray:
    """Progress indicator of each of ``num`` windows: its relative position, in ``[0, 0.9]``."""
    if num <= 1:
        return np.zeros(max(num, 1))
    return np.linspace(0.0, 0.9, num)
