"""The committed feature normaliser covers real windows and sampled triplets."""
from __future__ import annotations

import numpy as np

from models.data.normalizer import load_normalizer, natural_windows
from models.data.triplets import TripletSampler


def test_committed_normalizer_covers_real_and_edited_windows(small_corpus):
    norm = load_normalizer()
    assert all(l < h for l, h in zip(norm.lo, norm.hi))
    feats = norm.encode(natural_windows(small_corpus))
    assert feats.shape[-1] == 84 and np.abs(feats).max() <= 1.0
    b = TripletSampler(small_corpus, split="train").sample(200, np.random.default_rng(0))
    for key in ("edited", "original"):
        assert np.abs(norm.encode(b[key])).max() <= 1.0
    np.testing.assert_allclose(norm.decode(norm.encode(b["edited"])), b["edited"], atol=1e-5)
