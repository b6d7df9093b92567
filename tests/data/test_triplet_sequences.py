"""Sequence triplets (``TripletSampler(length=L)``, the evaluation's multi-window cases) and the pin on the
default-length triplets that training draws."""
import json
from pathlib import Path

import numpy as np
import pytest

from models.data.triplets import TripletConfig, TripletSampler
from motionrefit_addon.core.canonical import heading
from motionrefit_addon.core.windows import STRIDE, WINDOW
from tests.data.triplet_fingerprint import CONFIGS, fingerprints

GOLDEN = Path(__file__).with_name("golden_triplets.json")


def test_default_length_triplets_are_those_of_the_code_before_sequence_triplets(small_corpus):
    """Training runs from this code: at the default length ``sample(n, rng)`` must draw the same triplets as
    before sequences existed (the golden file was written by that code), for every pinned configuration."""
    golden = json.loads(GOLDEN.read_text())
    now = fingerprints(small_corpus)
    assert set(golden) == set(CONFIGS)
    for name in CONFIGS:
        g, n = golden[name], now[name]
        for key in ("instruction", "kind", "detail", "source_id", "target_id", "shape", "parts"):
            assert n[key] == g[key], f"{name}: {key} changed"
        for key in ("edited_frame_sums", "original_frame_sums", "edited_abs_sums", "progress", "edit_weight_sums"):
            np.testing.assert_allclose(n[key], g[key], atol=2e-4, err_msg=f"{name}: {key} changed")


@pytest.mark.parametrize("task", ["body_part", "style", "adjust"])
def test_sequence_triplets_span_several_windows(small_corpus, task):
    length = WINDOW + 2 * STRIDE
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={task: 1.0}), length=length)
    b = s.sample(12, np.random.default_rng(4))
    assert b["edited"].shape == b["original"].shape == (12, length, 28, 3)
    assert b["edit_weight"].shape == (12, length) and b["parts"].shape == (12, 5)
    assert all(k == task for k in b["kind"])
    # canonical in the sequence's first frame, and a real motion all the way (no held or repeated frames)
    np.testing.assert_allclose(heading(b["original"][:, 0].astype(np.float64)), 0.0, atol=1e-4)
    np.testing.assert_allclose(b["original"][:, 0, 0, [0, 2]], 0.0, atol=1e-5)
    step = np.linalg.norm(np.diff(b["original"], axis=1), axis=-1).max(axis=-1)   # (12, length-1)
    assert (step > 1e-4).mean() > 0.9
    # the edit changes the motion (beyond the first window too)
    late = np.abs(b["edited"][:, WINDOW:] - b["original"][:, WINDOW:]).max(axis=(1, 2, 3))
    assert (late > 0.02).mean() > 0.7
    # only clips that hold the whole sequence are drawn
    ids = small_corpus.ids
    for sid in b["source_id"]:
        assert small_corpus.lengths[ids.index(sid)] >= length


def test_a_sequence_starts_as_its_own_first_window(small_corpus):
    """The first 16 frames of a sequence source are a real window of the same clip (the window-0 view of a
    multi-window case is a single-window case)."""
    length = WINDOW + STRIDE
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"adjust": 1.0}), length=length)
    b = s.sample(6, np.random.default_rng(9))
    for i, sid in enumerate(b["source_id"]):
        k = small_corpus.ids.index(sid)
        clip = small_corpus.keypoints[small_corpus.clip_slice(k)].astype(np.float64)
        from models.data.triplets import canonicalize_windows
        windows = canonicalize_windows(np.stack([clip[j:j + length] for j in range(len(clip) - length + 1)]))
        err = np.abs(windows - b["original"][i].astype(np.float64)).max(axis=(1, 2, 3))
        assert err.min() < 1e-4


def test_sequence_triplets_refuse_what_they_cannot_build(small_corpus):
    with pytest.raises(ValueError, match="temporal"):
        TripletSampler(small_corpus, split="train", length=44)
    with pytest.raises(ValueError, match="at least one window"):
        TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"adjust": 1.0}), length=10)
    longest = int(small_corpus.lengths.max())
    with pytest.raises(ValueError, match="no clips"):
        TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"style": 1.0}), length=longest + 1)
