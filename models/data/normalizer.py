"""Fit the feature normaliser (:class:`motionrefit_addon.core.normalize.Normalizer`) over training
windows and store it as ``models/data/normalizer.json``.

The statistics cover every natural training window (stride 2 at the model rate, canonical) plus a
fixed-seed draw of training triplets (edited and original windows), so edits that leave the
natural range (arms raised higher, deeper crouches) still map inside [-1, 1]. The layout is the
pelvis-relative one (``root_relative=True``) with one range per channel.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from motionrefit_addon.core.normalize import FEATURES, MARGIN, Normalizer
from motionrefit_addon.core.windows import WINDOW

from .corpus import Corpus
from .splits import split_ids
from .triplets import TripletSampler, canonicalize_windows

NORMALIZER_PATH = Path(__file__).resolve().parent / "normalizer.json"
#: model v2's normaliser: ``normalizer.json``'s ranges, with the pelvis's ground-plane channels as velocities
NORMALIZER_V2_PATH = Path(__file__).resolve().parent / "normalizer_v2.json"


def natural_windows(corpus: Corpus, stride: int = 2) -> np.ndarray:
    """Every window of every clip at ``stride`` frames, canonical ``(N, 16, 28, 3)``."""
    out = []
    for i in range(len(corpus)):
        kp = corpus.keypoints[corpus.clip_slice(i)].astype(np.float64)
        starts = np.arange(0, len(kp) - WINDOW + 1, stride)
        out.append(kp[starts[:, None] + np.arange(WINDOW)])
    return canonicalize_windows(np.concatenate(out))


def fit_normalizer(corpus: Corpus | None = None, triplets: int = 20000, seed: int = 0,
                   path: Path | None = NORMALIZER_PATH, margin: float = MARGIN,
                   root_relative: bool = True) -> Normalizer:
    """Fit on the training split (or ``corpus``) and write ``path`` (unless ``None``)."""
    corpus = corpus if corpus is not None else Corpus.load(split_ids("train"))
    shape = (FEATURES,) if root_relative else (3,)
    lo, hi = np.full(shape, np.inf), np.full(shape, -np.inf)

    def update(windows: np.ndarray) -> None:
        nonlocal lo, hi
        x = Normalizer.to_layout(windows, root_relative).reshape(-1, *shape)
        lo, hi = np.minimum(lo, x.min(0)), np.maximum(hi, x.max(0))

    update(natural_windows(corpus))
    sampler = TripletSampler(corpus, split="train")
    rng = np.random.default_rng(seed)
    for start in range(0, triplets, 1000):
        b = sampler.sample(min(1000, triplets - start), rng)
        for key in ("edited", "original"):
            update(b[key])
    norm = Normalizer.from_range(lo, hi, margin=margin, root_relative=root_relative)
    if path is not None:
        Path(path).write_text(json.dumps({**norm.to_dict(), "margin": margin, "natural_windows_stride": 2,
                                          "triplets": triplets, "seed": seed, "split": "train",
                                          "clips": len(corpus)}, indent=1) + "\n")
    return norm


def fit_velocity_normalizer(base: Normalizer | None = None, corpus: Corpus | None = None,
                            path: Path | None = NORMALIZER_V2_PATH, margin: float = MARGIN) -> Normalizer:
    """The ``root_velocity_minmax`` normaliser of model v2: ``base``'s ranges (default: the committed
    ``normalizer.json``) for the 82 channels whose meaning is unchanged, so a network trained with
    ``base`` can be warm-started, and the pelvis's ground-plane channels refitted as per-frame
    displacements over every natural training window (stride 2), widened by ``margin``. Faster edits than
    the corpus's fastest frame are clamped at sampling (the range ends near 6 m/s)."""
    base = base or load_normalizer()
    if not base.root_relative or len(base.lo) != FEATURES:
        raise ValueError("the base normaliser must be pelvis-relative with one range per channel")
    corpus = corpus if corpus is not None else Corpus.load(split_ids("train"))
    windows = natural_windows(corpus)
    vel = Normalizer.to_layout(windows, True, True)[..., 1:, 0, :].reshape(-1, 3)
    lo, hi = np.array(base.lo), np.array(base.hi)
    for ch in (0, 2):
        a, b = float(vel[:, ch].min()), float(vel[:, ch].max())
        pad = max((b - a) * margin, 1e-3)
        lo[ch], hi[ch] = a - pad, b + pad
    norm = Normalizer(tuple(map(float, lo)), tuple(map(float, hi)), True, True)
    if path is not None:
        Path(path).write_text(json.dumps({**norm.to_dict(), "margin": margin, "natural_windows_stride": 2,
                                          "split": "train", "clips": len(corpus),
                                          "base": "normalizer.json (channels 1 and 3-83 unchanged)"}, indent=1) + "\n")
    return norm


def load_normalizer(path: Path | None = None) -> Normalizer:
    p = Path(path or NORMALIZER_PATH)
    if not p.exists():
        raise FileNotFoundError(f"{p} is missing: run `python -m models.data normalizer`")
    return Normalizer.from_dict(json.loads(p.read_text()))
