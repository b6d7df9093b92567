"""One task's table end to end on real Bandai windows: real networks (untrained, tiny), the real sampler,
the real evaluator class, the models.train checkpoint format."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def real_windows(bandai_bvh):
    from motionrefit_addon.core.axes import MODEL_FPS
    from motionrefit_addon.core.canonical import canonicalize
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.core.resample import resample_clip
    from motionrefit_addon.io.bandai import load_bandai_clip

    picks = [p for p in bandai_bvh if "dataset-2_wave-left-hand" in p.name][:2] + \
            [p for p in bandai_bvh if "dataset-2_walk_" in p.name][:2]
    wins = []
    for p in picks:
        kp = keypoints(resample_clip(load_bandai_clip(p), MODEL_FPS))
        for s in range(0, len(kp) - 16, 4):
            wins.append(canonicalize(kp[s:s + 16])[0])
    return np.stack(wins[:64]).astype(np.float32)


def test_task_table_end_to_end(tmp_path, real_windows):
    from models.eval.harness import TestSet, keypoints_moved_by
    from models.eval.pipeline import evaluate_task, find_checkpoints, load_networks, markdown_table
    from models.evaluator import EvaluatorConfig, RetrievalEvaluator
    from models.networks import Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig, numpy_coordinator_grad_fn
    from models.train import load_trained, merge_config
    from motionrefit_addon.core.skeleton import BODY_PARTS

    torch.set_num_threads(1)
    torch.manual_seed(0)
    n = len(real_windows)
    assert n >= 32
    n = 32
    cfg = merge_config({"model": {"d_model": 32, "n_layers": 1, "n_heads": 2},
                        "coordinator": {"d_model": 32, "n_layers": 1, "n_heads": 2},
                        "sampler": {"steps": 4, "coordinator_strength": 0.0}})
    (tmp_path / "full").mkdir()
    torch.save({"config": cfg, "denoiser": Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2)).state_dict(),
                "coordinator": Coordinator(CoordinatorConfig(d_model=32, n_layers=1, n_heads=2)).state_dict(),
                "normalizer": {"lo": [-1.5, -0.1, -1.0], "hi": [1.5, 2.0, 3.0]}, "step": 7}, tmp_path / "full" / "last.pt")
    found = find_checkpoints(tmp_path)
    assert set(found) == {"full"}
    nets = {"full": load_networks(found["full"], "full", threads=1)}
    # a torch checkpoint guides as its export would: the gradient of the logit (model v2's rule)
    assert nets["full"].coordinator_gradient == "logit"
    x, t = np.random.default_rng(1).uniform(-1, 1, (1, 16, 84)).astype(np.float32), np.full(1, 8.0, np.float32)
    p, g = nets["full"].coordinator_grad_fn(x, t)
    g_prob = numpy_coordinator_grad_fn(load_trained(found["full"]).coordinator)(x, t)[1]
    np.testing.assert_allclose(g * p[0] * (1 - p[0]), g_prob, rtol=1e-4, atol=1e-9)
    jm = np.zeros((n, 22), bool)
    jm[:, list(BODY_PARTS["left_arm"])] = True
    rng = np.random.default_rng(0)
    test = TestSet("body_part", real_windows[:n], real_windows[::-1][:n].copy(), ["wave the left hand"] * n,
                   rng.normal(size=(n, 384)).astype(np.float32), keypoints_moved_by(jm))
    evaluator = RetrievalEvaluator(EvaluatorConfig(d_model=32, n_layers=1, latent=16))
    rows = evaluate_task(evaluator, test, nets, runs=2, steps=None, guidance=None, coordinator_strength=1.0,
                         log=lambda *_: None)
    by = {r.method: r for r in rows}
    assert [r.method for r in rows] == ["real", "mdm_bp", "no_mcm", "no_coord", "full"]
    assert by["no_mcm"].status == "not trained"
    real = by["real"].summary
    assert real["E2T R@1"] == (100.0, 0.0) and real["E2T AvgR"] == (1.0, 0.0) and real["FID"][0] == pytest.approx(0.0, abs=1e-6)
    # the plain-units columns: the targets are 0 cm from themselves and as far from the sources as measured here
    gap = 100.0 * np.linalg.norm(test.target - test.original, axis=-1).mean()
    assert real["Err cm"][0] == pytest.approx(0.0, abs=1e-9) and real["Moved cm"][0] == pytest.approx(gap)
    assert by["full"].summary["Err cm"][0] > 0.5
    for m in ("mdm_bp", "no_coord", "full"):
        assert by[m].status == "ok" and by[m].settings["steps"] == 4
        assert 1.0 <= by[m].summary["E2T AvgR"][0] <= 32.0 and 0.0 <= by[m].summary["FS"][0] <= 1.0
    assert by["full"].settings["coordinator_strength"] == 1.0
    table = markdown_table(rows)
    assert "not trained" in table and table.count("\n") == 2 + 5


def test_coordinator_strength_is_chosen_from_the_grid(tmp_path, real_windows):
    from models.eval.harness import Networks, TestSet
    from models.eval.pipeline import choose_coordinator_strength
    from models.evaluator import EvaluatorConfig, RetrievalEvaluator
    from models.networks import (Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig,
                                 numpy_coordinator_grad_fn, numpy_denoise_fn)
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.schedulers import DDIMScheduler
    from motionrefit_addon.core.settings import EditSettings

    torch.set_num_threads(1)
    torch.manual_seed(1)
    nets = Networks("full", numpy_denoise_fn(Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2))),
                    numpy_coordinator_grad_fn(Coordinator(CoordinatorConfig(d_model=32, n_layers=1, n_heads=2))),
                    Normalizer((-1.5, -0.1, -1.0), (1.5, 2.0, 3.0)), DDIMScheduler(), "x0", EditSettings(steps=3))
    w = real_windows[:32]
    val = TestSet("body_part", w, w[::-1].copy(), ["x"] * 32, np.random.default_rng(0).normal(size=(32, 384)).astype(np.float32))
    ev = RetrievalEvaluator(EvaluatorConfig(d_model=32, n_layers=1, latent=16))
    best, scores = choose_coordinator_strength(ev, val, nets, grid=(0.0, 50.0), log=lambda *_: None)
    assert best in (0.0, 50.0) and set(scores) == {"0.0", "50.0"}
    assert best == min((0.0, 50.0), key=lambda s: (round(scores[str(s)]["E2T AvgR"], 6), s))
    assert scores["0.0"]["FID"] != scores["50.0"]["FID"]  # the strength reaches the sampler
