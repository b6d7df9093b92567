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


def load_normalizer(path: Path | None = None) -> Normalizer:
    p = Path(path or NORMALIZER_PATH)
    if not p.exists():
        raise FileNotFoundError(f"{p} is missing: run `python -m models.data normalizer`")
    return Normalizer.from_dict(json.loads(p.read_text()))
