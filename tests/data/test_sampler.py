"""TripletSampler / CoordinatorSampler on a handful of real clips."""
from __future__ import annotations

import numpy as np
import pytest

from models.data import adjust as A
from models.data.triplets import (CoordinatorSampler, TripletConfig, TripletSampler, canonicalize_windows,
                                  span_weights)
from motionrefit_addon.core.canonical import canonicalize, heading
from motionrefit_addon.core.skeleton import KEYPOINT_NAMES

KP = {n: i for i, n in enumerate(KEYPOINT_NAMES)}


@pytest.fixture(scope="module")
def sampler(small_corpus):
    return TripletSampler(small_corpus, split="train")


def test_output_contract(sampler):
    b = sampler.sample(48, np.random.default_rng(0))
    for key in ("edited", "original"):
        assert b[key].shape == (48, 16, 28, 3) and b[key].dtype == np.float32
        first = b[key][:, 0].astype(np.float64)
        np.testing.assert_allclose(first[:, 0, [0, 2]], 0.0, atol=1e-5)  # pelvis above the origin
        np.testing.assert_allclose(heading(first), 0.0, atol=1e-4)       # facing +Z
    assert b["progress"].shape == (48,) and np.all((b["progress"] >= 0) & (b["progress"] < 1))
    assert len(b["instruction"]) == len(b["kind"]) == len(b["detail"]) == 48
    assert all(isinstance(s, str) and s and "{" not in s for s in b["instruction"])
    assert set(b["kind"]) <= {"body_part", "style", "adjust", "temporal"}
    assert b["edit_weight"].shape == (48, 16)


def test_canonicalisation_matches_core(small_corpus):
    kp = small_corpus.keypoints[:64].astype(np.float64).reshape(4, 16, 28, 3)
    batched = canonicalize_windows(kp)
    for i in range(4):
        np.testing.assert_allclose(batched[i], canonicalize(kp[i])[0], atol=1e-12)


def test_deterministic_for_a_seed(sampler, small_corpus):
    a = sampler.sample(32, np.random.default_rng(7))
    b = TripletSampler(small_corpus, split="train").sample(32, np.random.default_rng(7))
    c = sampler.sample(32, np.random.default_rng(8))
    for k in ("edited", "original", "progress"):
        np.testing.assert_array_equal(a[k], b[k])
    assert a["instruction"] == b["instruction"] and a["detail"] == b["detail"]
    assert not np.array_equal(a["edited"], c["edited"])


@pytest.mark.parametrize("kind", ["body_part", "style", "adjust", "temporal"])
def test_each_kind_alone_edits_something(small_corpus, kind):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={kind: 1.0}))
    b = s.sample(24, np.random.default_rng(1))
    assert set(b["kind"]) == {kind}
    diff = np.abs(b["edited"] - b["original"]).max(axis=(1, 2, 3))
    if kind == "temporal":  # windows outside the edited span are unchanged
        outside = b["edit_weight"].max(axis=1) == 0
        assert np.all(diff[outside] < 1e-4)
        assert np.mean(diff[~outside] > 0.01) > 0.5
    else:
        assert np.mean(diff > 0.01) > 0.8


def test_arm_replacement_leaves_the_legs_alone(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"body_part": 1.0}))
    b = s.sample(64, np.random.default_rng(2))
    legs = [KP[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle", "left_foot", "right_foot")]
    arm_edits = [i for i, d in enumerate(b["detail"]) if d.endswith("_arm") or d.endswith("both_arms")]
    assert len(arm_edits) > 5
    for i in arm_edits:
        np.testing.assert_allclose(b["edited"][i][:, legs], b["original"][i][:, legs], atol=1e-5)


def test_fixed_pairs_only_uses_real_pairs(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(fixed_pairs_only=True))
    b = s.sample(40, np.random.default_rng(3))
    assert set(b["kind"]) <= {"body_part", "style"}
    for d in b["detail"]:
        assert d.startswith("pair:wave-") or d.startswith("pair:raise-") or d.endswith(":whole")


def test_validation_uses_held_out_phrasings(small_corpus):
    train = TripletSampler(small_corpus, split="train").sample(400, np.random.default_rng(4))["instruction"]
    val = TripletSampler(small_corpus, split="val").sample(400, np.random.default_rng(4))["instruction"]
    assert not set(train) & set(val)
    assert len(set(train)) > 150  # real variety


def test_adjustments_do_what_they_say(clip_by_id):
    clip = clip_by_id["dataset-2_walk_normal_001"].slice(0, 48)
    from motionrefit_addon.core.resample import resample_clip
    c10 = resample_clip(clip, 10.0)
    rot = c10.rotations[None, :16, :22].copy()
    root = c10.root_positions[None, :16].copy()
    from models.data.blend import body_keypoints
    base = body_keypoints(c10.skeleton, rot, root)
    up, _ = A.apply("raise_arm", c10.skeleton, rot, root, np.array([np.radians(30)]), side="left")
    kp = body_keypoints(c10.skeleton, up, root)
    assert (kp[..., KP["left_elbow"], 1] - base[..., KP["left_elbow"], 1]).mean() > 0.04
    np.testing.assert_allclose(kp[..., KP["right_wrist"], :], base[..., KP["right_wrist"], :], atol=1e-12)
    lean, _ = A.apply("lean_forward", c10.skeleton, rot, root, np.array([np.radians(20)]))
    kp = body_keypoints(c10.skeleton, lean, root)
    fwd = lambda k: (k[..., KP["head"], :] - k[..., KP["pelvis"], :])
    # the head moves along the body's facing direction (pelvis heading) when leaning forward
    facing = np.stack([np.sin(heading(base[0])), np.zeros(16), np.cos(heading(base[0]))], -1)
    assert ((fwd(kp) - fwd(base))[0] * facing).sum(-1).mean() > 0.05
    bent, _ = A.apply("bend_knees", c10.skeleton, rot, root, np.array([np.radians(20)]))
    from motionrefit_addon.core import quaternion as Q
    j = 4  # left_knee
    assert np.all(Q.angle_between(Q.identity(), bent[0, :, j]) >= Q.angle_between(Q.identity(), rot[0, :, j]) - 1e-9)


def test_ground_fix_keeps_the_feet_on_the_floor(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"adjust": 1.0}))
    b = s.sample(120, np.random.default_rng(5))
    feet = [7, 8, 10, 11]
    knees = [i for i, d in enumerate(b["detail"]) if d.startswith("adjust:bend_knees")]
    assert knees
    for i in knees:
        np.testing.assert_allclose(b["edited"][i][:, feet, 1].min(-1), b["original"][i][:, feet, 1].min(-1), atol=1e-4)


def test_span_weights_ramp_smoothly():
    frames = np.arange(40, dtype=float)[None]
    w = span_weights(frames, np.array([10.0]), np.array([20.0]), 4.0)[0]
    assert w[0] == 0 and w[15] == 1 and w[39] == 0
    assert 0 < w[10] < 1 and np.all(np.abs(np.diff(w)) <= 0.5)


def test_coordinator_sampler_is_half_natural(small_corpus):
    cs = CoordinatorSampler(small_corpus)
    b = cs.sample(64, np.random.default_rng(0))
    assert b["window"].shape == (64, 16, 28, 3) and b["label"].shape == (64,)
    assert b["label"].sum() == 32
    assert {p for p, l in zip(b["part"], b["label"]) if l == 1} == {"natural"}
    c = cs.sample(64, np.random.default_rng(0))
    np.testing.assert_array_equal(b["window"], c["window"])


def test_alignment_cache_gives_the_same_triplets(small_corpus, tmp_path):
    cache = tmp_path / "alignments.npz"
    first = TripletSampler(small_corpus, split="train")
    assert first.precompute_alignments(cache) == sum(len(v) for v in first.style_pairs.values()) > 0
    second = TripletSampler(small_corpus, split="train")
    assert second.precompute_alignments(cache) == 0
    lazy = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"style": 1.0}))
    cached = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"style": 1.0}))
    cached.precompute_alignments(cache)
    a, b = lazy.sample(16, np.random.default_rng(9)), cached.sample(16, np.random.default_rng(9))
    np.testing.assert_array_equal(a["edited"], b["edited"])


def test_adjustments_go_where_they_show(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"adjust": 1.0}))
    b = s.sample(300, np.random.default_rng(11))
    content = {lab.id: lab.content for lab in small_corpus.labels}
    for d, src in zip(b["detail"], b["source_id"]):
        name, side = d.split(":")[1:3]
        adj = A.ADJUSTMENTS[name]
        assert adj.applies(content[src]), (d, src)
        if adj.sided and A.content_side(content[src]):
            assert side == A.content_side(content[src])
    assert any(d.startswith("adjust:lower_arm") for d in b["detail"])


def test_paired_takes_keep_their_own_timing(small_corpus):
    keep = TripletSampler(small_corpus, split="train")
    warped = TripletSampler(small_corpus, split="train", config=TripletConfig(keep_timing=False))
    n, x = small_corpus.index("dataset-2_walk_normal_001"), small_corpus.index("dataset-2_walk_elderly_001")
    starts = np.array([0, 5, int(small_corpus.lengths[n]) - 16])
    a = keep.corresponding_frames(np.array([n] * 3), np.array([x] * 3), starts)
    b = warped.corresponding_frames(np.array([n] * 3), np.array([x] * 3), starts)
    warp = keep.warp(n, x)
    np.testing.assert_allclose(np.diff(a, axis=1), 1.0)
    assert np.all(a[:, -1] <= small_corpus.lengths[x] - 1)
    np.testing.assert_allclose(a[:2, 0], warp[starts[:2]])
    np.testing.assert_allclose(b, np.stack([warp[s:s + 16] for s in starts]))


def test_style_on_the_upper_half_shares_the_extra_lower_body(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"style": 1.0}, style_half_prob=1.0))
    b = s.sample(40, np.random.default_rng(12))
    legs = [KP[n] for n in ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                            "right_ankle", "left_foot", "right_foot")]
    upper = [i for i, d in enumerate(b["detail"]) if d.endswith(":upper")]
    assert upper and all(d.endswith((":upper", ":lower")) for d in b["detail"])
    for i in upper:
        np.testing.assert_allclose(b["edited"][i][:, legs], b["original"][i][:, legs], atol=1e-5)
        assert np.abs(b["edited"][i] - b["original"][i]).max() > 0.01  # the upper body did change


def test_sheet_and_bench_run_on_a_small_corpus(small_corpus, tmp_path):
    from models.data.bench import run_bench
    from models.data.sheet import draw_sheet
    out = draw_sheet(tmp_path / "sheet.png", corpus=small_corpus, per_kind=1)
    assert out.stat().st_size > 10_000
    report = run_bench(batch=32, seconds=0.2, corpus=small_corpus, alignment_cache=None)
    assert "TripletSampler" in report and "windows per CPU second" in report
