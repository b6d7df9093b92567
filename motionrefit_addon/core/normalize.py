"""Normalisation of canonical keypoint windows to network features, and back.

Features are ``(..., 84)`` float32, joint-major (keypoint ``j`` is channels ``3j..3j+2``), in ``[-1, 1]``
over the training data. Three layouts, told apart by ``kind``:

``root_velocity=True`` (``kind: "root_velocity_minmax"``, model v2)
    as ``root_relative`` below, except that the pelvis's ground-plane channels (x and z, channels 0 and 2)
    are its per-frame displacement ``p[f] - p[f-1]`` in the window's canonical frame (frame 0 keeps
    ``p[0]``, which is 0 for a canonical window); its height (channel 1) stays absolute. Decoding sums
    the displacements over the window's frames (axis -3), so these features exist only for frame
    sequences ``(..., F, 28, 3)``. As an absolute channel the root had 3.4-6.2 m per feature unit, so a
    change of pace was below the loss's resolution and classifier-free guidance extrapolated the corpus's
    pace; as a velocity the same channels resolve about 0.3-0.5 m per frame per unit (0.03-0.05 m/s at
    10 fps per 0.01 units), and "keep the source's pace" is copying the original's channels.
``root_relative=True`` (``kind: "root_relative_minmax"``, the first retrained model)
    keypoint 0 (the pelvis) stays in the canonical window frame; keypoints 1..27 are taken relative to
    the pelvis of the same frame. Each of the 84 channels is min/max-scaled on its own. A per-axis
    scale shared by all joints (below) is dominated by the root travelling up to 10 m in a fast
    window, so a centimetre of hand motion was only 0.002 feature units; relative to the pelvis each
    channel spans about a metre or less, so the same centimetre is 0.01 (wrists) to 0.16 (hips) units.
    The pelvis channels keep the wide range (about 6 m per unit along z), and they are 3 of the 84 in
    the loss.
``root_relative=False`` (``kind: "minmax"``, the reference method's scheme; old manifests with only
    ``lo``/``hi`` of length 3)
    absolute canonical positions, each axis min/max-scaled with statistics shared by all joints.

The statistics are computed once from training windows (``models/data/normalizer.py``) and shipped in
the weights manifest, so training and the add-on use the same numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import NUM_KEYPOINTS

FEATURES = NUM_KEYPOINTS * 3  # 84
#: kind -> (root_relative, root_velocity)
KINDS = {"minmax": (False, False), "root_relative_minmax": (True, False), "root_velocity_minmax": (True, True)}
#: the pelvis's ground-plane feature channels (x, z): per-frame displacements in the velocity layout
ROOT_GROUND_CHANNELS = (0, 2)
#: each range is widened by this fraction on both sides. The sampler clamps x0 estimates to [-1, 1], so
#: the margin is the headroom for characters with longer limbs than the training skeleton and for
#: classifier-free guidance pushing past the data (5 % clamped a guided "raise the arm" at the data's
#: own maximum; 20 % leaves a 1.3 m reach 25 cm of room).
MARGIN = 0.2


@dataclass(frozen=True)
class Normalizer:
    lo: tuple[float, ...]   # 3 (shared per axis) or 84 (per channel) values, in the layout's units (metres)
    hi: tuple[float, ...]
    root_relative: bool = False
    root_velocity: bool = False   # pelvis x/z as per-frame displacements (needs root_relative)

    def __post_init__(self):
        lo, hi = np.asarray(self.lo, dtype=np.float64), np.asarray(self.hi, dtype=np.float64)
        if lo.shape != hi.shape or lo.shape not in ((3,), (FEATURES,)):
            raise ValueError(f"normaliser lo/hi must both have 3 or {FEATURES} values, got {lo.shape} and {hi.shape}")
        if not np.all(hi > lo):
            raise ValueError("normaliser hi must exceed lo in every channel")
        if self.root_velocity and not (self.root_relative and lo.shape == (FEATURES,)):
            raise ValueError("a root-velocity normaliser must be pelvis-relative with one range per channel")

    @property
    def kind(self) -> str:
        return next(k for k, v in KINDS.items() if v == (self.root_relative, self.root_velocity))

    # --- the layout (metres -> metres), before scaling -------------------------------------------------
    @staticmethod
    def to_layout(kp: np.ndarray, root_relative: bool, root_velocity: bool = False) -> np.ndarray:
        """``(..., 28, 3)`` canonical keypoints -> the same shape in the layout (pelvis-relative when asked;
        with ``root_velocity`` the pelvis's x/z become per-frame displacements along axis -3)."""
        x = np.array(kp, dtype=np.float64)
        if root_relative:
            x[..., 1:, :] -= x[..., :1, :]
        if root_velocity:
            if x.ndim < 3:
                raise ValueError(f"root-velocity features need a frame axis (..., frames, 28, 3), got {x.shape}")
            ground = x[..., :, 0, ::2].copy()
            x[..., 1:, 0, ::2] = np.diff(ground, axis=-2)
        return x

    @staticmethod
    def from_layout(x: np.ndarray, root_relative: bool, root_velocity: bool = False) -> np.ndarray:
        kp = np.array(x, dtype=np.float64)
        if root_velocity:
            if kp.ndim < 3:
                raise ValueError(f"root-velocity features need a frame axis (..., frames, 28, 3), got {kp.shape}")
            kp[..., :, 0, ::2] = np.cumsum(kp[..., :, 0, ::2], axis=-2)
        if root_relative:
            kp[..., 1:, :] += kp[..., :1, :]
        return kp

    @classmethod
    def fit(cls, canonical_windows: np.ndarray, margin: float = MARGIN, root_relative: bool = True,
            root_velocity: bool = False) -> "Normalizer":
        """Fit min/max to ``(..., 28, 3)`` canonical keypoints, widened by ``margin`` of the range: per channel
        (84 values) when ``root_relative``, per axis (3 values) otherwise."""
        x = cls.to_layout(canonical_windows, root_relative, root_velocity)
        pts = x.reshape(-1, FEATURES) if root_relative else x.reshape(-1, 3)
        return cls.from_range(pts.min(0), pts.max(0), margin=margin, root_relative=root_relative,
                              root_velocity=root_velocity)

    @classmethod
    def from_range(cls, lo, hi, margin: float = MARGIN, root_relative: bool = True,
                   root_velocity: bool = False) -> "Normalizer":
        """From the data's min/max in the layout (84 values, or 3 when not ``root_relative``), widened by
        ``margin`` of each range on both sides."""
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        pad = np.maximum((hi - lo) * margin, 1e-3)
        return cls(tuple(map(float, lo - pad)), tuple(map(float, hi + pad)), root_relative, root_velocity)

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        kind = d.get("kind", "minmax")
        if kind not in KINDS:
            raise ValueError(f"unknown normaliser kind {kind!r} (known: {', '.join(KINDS)}); "
                             "the weights were made by a newer MotionReFit: update the add-on")
        return cls(tuple(map(float, d["lo"])), tuple(map(float, d["hi"])), *KINDS[kind])

    def to_dict(self) -> dict:
        return {"kind": self.kind, "lo": list(self.lo), "hi": list(self.hi)}

    def _scale(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        if lo.shape == (3,):
            lo, hi = np.tile(lo, NUM_KEYPOINTS), np.tile(hi, NUM_KEYPOINTS)
        return lo, hi

    def encode(self, kp: np.ndarray) -> np.ndarray:
        """``(..., 28, 3)`` canonical keypoints (metres) -> ``(..., 84)`` float32 features."""
        x = self.to_layout(kp, self.root_relative, self.root_velocity)
        x = x.reshape(x.shape[:-2] + (FEATURES,))
        lo, hi = self._scale()
        return (-1.0 + 2.0 * (x - lo) / (hi - lo)).astype(np.float32)

    def decode(self, x: np.ndarray) -> np.ndarray:
        """``(..., 84)`` features -> ``(..., 28, 3)`` canonical keypoints (float64, metres)."""
        lo, hi = self._scale()
        y = lo + (np.asarray(x, dtype=np.float64) + 1.0) * 0.5 * (hi - lo)
        return self.from_layout(y.reshape(y.shape[:-1] + (NUM_KEYPOINTS, 3)), self.root_relative, self.root_velocity)

    def metres_per_unit(self) -> np.ndarray:
        """``(84,)`` metres per feature unit of each channel (half the channel's range)."""
        lo, hi = self._scale()
        return (hi - lo) / 2.0
