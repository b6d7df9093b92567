"""Normalisation of canonical keypoint windows to network features, and back.

Features are ``(..., 84)`` float32, joint-major (keypoint ``j`` is channels ``3j..3j+2``),
each axis min/max-scaled to ``[-1, 1]`` with statistics shared by all joints and frames
(the reference method's scheme). The statistics are computed once from training windows
and shipped in the weights manifest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import NUM_KEYPOINTS

FEATURES = NUM_KEYPOINTS * 3  # 84


@dataclass(frozen=True)
class Normalizer:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def fit(cls, canonical_windows: np.ndarray, margin: float = 0.05) -> "Normalizer":
        """Fit per-axis min/max to ``(..., 28, 3)`` canonical keypoints, widened by ``margin`` of the range."""
        pts = np.asarray(canonical_windows, dtype=np.float64).reshape(-1, 3)
        lo, hi = pts.min(0), pts.max(0)
        pad = (hi - lo) * margin
        return cls(tuple(map(float, lo - pad)), tuple(map(float, hi + pad)))

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(tuple(map(float, d["lo"])), tuple(map(float, d["hi"])))

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi)}

    def encode(self, kp: np.ndarray) -> np.ndarray:
        """``(..., 28, 3)`` canonical keypoints (metres) -> ``(..., 84)`` float32 features."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        x = -1.0 + 2.0 * (np.asarray(kp, dtype=np.float64) - lo) / (hi - lo)
        return x.reshape(x.shape[:-2] + (FEATURES,)).astype(np.float32)

    def decode(self, x: np.ndarray) -> np.ndarray:
        """``(..., 84)`` features -> ``(..., 28, 3)`` canonical keypoints (float64, metres)."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        x = np.asarray(x, dtype=np.float64).reshape(np.shape(x)[:-1] + (NUM_KEYPOINTS, 3))
        return lo + (x + 1.0) * 0.5 * (hi - lo)
