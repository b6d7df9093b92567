"""Metric functions on constructed cases whose answer is known."""
from __future__ import annotations

import math

import numpy as np
import pytest

from models.eval import metrics as M


def _tmr_style_ranks(sim):
    """Independent re-derivation of TMR's tie-averaged rank: average sorted position of the GT value."""
    dists = -np.asarray(sim, dtype=np.float64)
    out = []
    for i, row in enumerate(dists):
        pos = np.nonzero(np.sort(row) == row[i])[0]
        out.append(pos.mean())
    return np.array(out)


def test_perfect_retrieval_has_rank_one():
    emb = np.random.default_rng(0).normal(size=(32, 16))
    ranks = M.retrieval_ranks(M.cosine_similarity_matrix(emb, emb))
    m = M.recall_metrics(ranks)
    assert np.all(ranks == 0)
    assert m["R@1"] == 100.0 and m["AvgR"] == 1.0 and m["MedR"] == 1.0


def test_worst_case_rank_is_last():
    n = 8
    sim = np.eye(n) * -1.0  # the correct item is the least similar one
    ranks = M.retrieval_ranks(sim)
    assert np.all(ranks == n - 1)
    m = M.recall_metrics(ranks, ks=(1, 3))
    assert m["R@1"] == 0.0 and m["R@3"] == 0.0 and m["AvgR"] == n


def test_all_ties_average_to_middle_rank():
    n = 32
    ranks = M.retrieval_ranks(np.ones((n, n)))
    assert np.allclose(ranks, (n - 1) / 2)
    assert M.recall_metrics(ranks)["AvgR"] == pytest.approx((n + 1) / 2)


def test_ranks_match_sorted_position_averaging_with_ties():
    rng = np.random.default_rng(1)
    for _ in range(20):
        sim = rng.integers(0, 4, size=(12, 12)).astype(float)  # many ties
        np.testing.assert_allclose(M.retrieval_ranks(sim), _tmr_style_ranks(sim))


def test_recall_at_k_counts_partial_ranks():
    m = M.recall_metrics(np.array([0.0, 0.5, 1.0, 2.0]), ks=(1, 2))
    assert m["R@1"] == 50.0 and m["R@2"] == 75.0
    assert m["AvgR"] == pytest.approx(1.875)


def test_galleries_follow_motionfix_shuffle():
    gal = M.gallery_indices(70, 32, seed=0)
    idx = np.arange(70)
    np.random.seed(0)
    np.random.shuffle(idx)
    assert len(gal) == 2
    np.testing.assert_array_equal(np.concatenate(gal), idx[:64])
    with pytest.raises(ValueError, match="at least 32"):
        M.gallery_indices(31)


def test_batched_retrieval_copy_of_source_scores_avgr_one():
    src = np.random.default_rng(2).normal(size=(64, 8))
    assert M.batched_retrieval(src, src.copy())["AvgR"] == 1.0
    # A generated set that is a constant vector ties everywhere: middle rank.
    const = np.ones_like(src)
    assert M.batched_retrieval(src, const)["AvgR"] == pytest.approx(16.5)


def test_fid_zero_for_identical_sets_and_mean_shift():
    a = np.random.default_rng(3).normal(size=(500, 6))
    assert M.frechet_distance(a, a) == pytest.approx(0.0, abs=1e-8)
    shift = np.array([1.0, -2.0, 0, 0, 0, 0.5])
    assert M.frechet_distance(a, a + shift) == pytest.approx(float(shift @ shift), rel=1e-9)


def test_fid_scaled_set_matches_closed_form():
    a = np.random.default_rng(4).normal(size=(400, 3))
    s = np.cov(a, rowvar=False)
    # b = 2a: S_b = 4 S_a, mean 2 mu: FID = |mu|^2 + tr(S) + 4 tr(S) - 2 tr(2 S) = |mu|^2 + tr(S)
    mu = a.mean(0)
    assert M.frechet_distance(a, 2 * a) == pytest.approx(float(mu @ mu + np.trace(s)), rel=1e-8)


def test_fid_matches_general_eigen_formula():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 5)) @ rng.normal(size=(5, 5))
    b = rng.normal(size=(200, 5)) @ rng.normal(size=(5, 5)) + 0.3
    sa, sb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    tr = np.sum(np.sqrt(np.linalg.eigvals(sa @ sb).real))
    expect = np.sum((a.mean(0) - b.mean(0)) ** 2) + np.trace(sa) + np.trace(sb) - 2 * tr
    assert M.frechet_distance(a, b) == pytest.approx(expect, rel=1e-7)


def _feet_motion(frames, speed, height, fps):
    """28 keypoints, all at ``height`` metres, moving along +Z at ``speed`` m/s."""
    t = np.arange(frames) / fps
    p = np.zeros((frames, 28, 3))
    p[..., 1] = height
    p[..., 2] = (speed * t)[:, None]
    return p


@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_foot_score_known_values(fps):
    assert M.foot_score(_feet_motion(20, 0.0, 0.0, fps), fps) == pytest.approx(1.0)
    assert M.foot_score(_feet_motion(20, 0.05, 0.03, fps), fps) == pytest.approx(1.0)  # under both thresholds
    assert M.foot_score(_feet_motion(20, 1.0, 0.0, fps), fps) == pytest.approx(math.exp(-0.925))
    assert M.foot_score(_feet_motion(20, 0.0, 0.15, fps), fps) == pytest.approx(math.exp(-0.10))
    assert M.foot_score(_feet_motion(20, 0.0, -0.25, fps), fps) == pytest.approx(math.exp(-0.20))  # below floor
    assert M.foot_score(_feet_motion(20, 2.0, 0.25, fps), fps) == pytest.approx(math.exp(-1.925 - 0.20))


def test_foot_score_uses_the_slowest_lowest_foot():
    fps = 10.0
    p = _feet_motion(12, 3.0, 0.4, fps)
    p[:, 10, :] = [0.1, 0.0, 0.5]  # left_foot planted on the floor: the min over feet
    assert M.foot_score(p, fps) == pytest.approx(1.0)
    p[:, 10, :] = [0.1, 0.4, 0.5]  # static but 0.4 m up; a hand on the floor does not count
    p[:, 20, :] = [0.1, 0.0, 0.5]
    assert M.foot_score(p, fps) == pytest.approx(math.exp(-0.35))


def test_diversity_of_gaussian_cloud_matches_expected_distance():
    d = 256
    emb = np.random.default_rng(6).normal(size=(2000, d))
    # E|x - y| for x, y ~ N(0, I_d): 2 Gamma((d+1)/2) / Gamma(d/2)
    expect = 2 * math.exp(math.lgamma((d + 1) / 2) - math.lgamma(d / 2))
    got = M.diversity(emb, np.random.default_rng(0))
    assert got == pytest.approx(expect, rel=0.02)
    assert M.diversity(np.zeros((50, 3)), np.random.default_rng(0)) == 0.0


def test_mean_ci95():
    mean, half = M.mean_ci95([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5
    assert half == pytest.approx(1.96 * math.sqrt(1.25) / 2)
    assert M.mean_ci95([5.0]) == (5.0, 0.0)
