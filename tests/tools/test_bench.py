"""tools/bench.py: the speed benchmark, its reference row on the weights themselves (no checkpoint), and the
ONNX networks evaluated in torch eager (models.eval.onnx_torch) against onnxruntime."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from tools import bench


def test_bench_last_line_is_json(tiny_weights, capsys):
    assert bench.main(["--seconds", "3", "--weights", str(tiny_weights), "--steps", "2", "--no-reference"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    for key in ("e2e_s", "fit_s", "peak_mb", "sampler_s", "denoiser_calls", "reference_s", "speedup",
                "reference_skipped", "reference_extrapolated", "settings"):
        assert key in summary
    assert summary["reference_s"] is None and summary["speedup"] is None
    assert "reference loop: skipped" in out and "--no-reference" in summary["reference_skipped"]
    assert summary["clip_frames"] == 91 and summary["denoiser_calls"] == summary["windows"] * 2 > 0
    assert summary["settings"]["steps"] == 2 and summary["steps"] == 2
    assert 0 < summary["fit_s"] < summary["e2e_s"]
    # the variations row: one batched run of 4 candidates, as many (batched) network calls as one edit
    assert summary["variations"] == 4 and summary["variations_s"] > 0 and summary["variations_ratio"] > 0
    assert summary["variations_denoiser_calls"] == summary["denoiser_calls"]
    assert "variations: N=1" in out and "N=4" in out


def test_variations_row_can_be_skipped_and_is_checked(tiny_weights, capsys):
    args = ["--seconds", "3", "--weights", str(tiny_weights), "--steps", "2", "--no-reference"]
    assert bench.main(args + ["--variations", "0"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["variations"] == 0 and summary["variations_s"] is None and "variations: N=1" not in out
    assert bench.main(args + ["--variations", "9"]) == 2
    assert "variations must be at most 8" in capsys.readouterr().err


def test_bad_setting_is_an_argument_error(tiny_weights, capsys):
    assert bench.main(["--seconds", "3", "--weights", str(tiny_weights), "--guidance", "nan", "--no-reference"]) == 2
    assert "guidance must be a finite number" in capsys.readouterr().err


def test_peak_memory_without_the_resource_module(monkeypatch):
    """Windows has no ``resource``: the bench must still import and report (``None`` off Windows)."""
    monkeypatch.setitem(sys.modules, "resource", None)          # import resource -> ImportError
    value = bench.peak_rss_mb()
    assert value is None if sys.platform != "win32" else value > 0
    monkeypatch.undo()
    assert bench.peak_rss_mb() > 10.0                           # Unix: ru_maxrss of this process


@pytest.mark.torch
def test_reference_row_runs_on_the_weights_without_a_checkpoint(tiny_weights):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    report = bench.run_bench(seconds=3.0, weights=tiny_weights, steps=2, threads=1, reference_windows=1)
    s = report["summary"]
    assert s["reference_skipped"] is None and s["reference_s"] > 0 and s["speedup"] > 0
    assert s["reference_weights"] == str(tiny_weights)
    assert s["reference_windows_timed"] == 1 and s["reference_extrapolated"] is True
    assert s["reference_denoiser_calls"] == s["windows"] * 100 * 2          # DDPM steps x (cond, uncond)
    assert "speed-up:" in bench.format_report(report)


@pytest.mark.torch
@pytest.mark.parametrize("folder", ["tiny", "shipped"])
def test_onnx_networks_in_torch_match_onnxruntime(tiny_weights, folder):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from models.eval.onnx_torch import coordinator_from_onnx, denoiser_from_onnx, parity
    from motionrefit_addon.core.weights import DEFAULT_FOLDER

    where = tiny_weights if folder == "tiny" else DEFAULT_FOLDER
    den = denoiser_from_onnx(where / "denoiser.onnx")
    assert parity(den, where / "denoiser.onnx", batch=2) < 1e-4
    coord = coordinator_from_onnx(where / "coordinator.onnx")
    x = torch.from_numpy(np.random.default_rng(1).uniform(-1, 1, (1, 16, 84)).astype(np.float32)).requires_grad_(True)
    score = torch.sigmoid(coord(x, torch.zeros(1)))
    score.sum().backward()                           # the reference loop's guidance step
    want_score, want_grad = ort.InferenceSession(str(where / "coordinator.onnx")).run(
        None, {"x": x.detach().numpy(), "t": np.zeros(1, np.float32)})
    np.testing.assert_allclose(score.detach().numpy(), want_score, atol=1e-5)
    np.testing.assert_allclose(x.grad.numpy(), want_grad, atol=1e-5 * max(1.0, np.abs(want_grad).max()))


@pytest.mark.torch
def test_onnx_coordinator_in_torch_reads_the_gradient_convention(tiny_weights):
    """A graph of the ``logit`` convention: its ``grad`` is d logit / dx as is; of ``probability``: divided by
    p (1 - p). The reference loop's ``sigmoid(logit).backward()`` then gets d p / dx either way."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from models.eval.onnx_torch import coordinator_from_onnx

    path = tiny_weights / "coordinator.onnx"
    x_np = np.random.default_rng(2).uniform(-1, 1, (1, 16, 84)).astype(np.float32)
    score, grad = ort.InferenceSession(str(path)).run(None, {"x": x_np, "t": np.full(1, 8.0, np.float32)})
    p = float(score[0])
    for gradient, want in (("logit", grad), ("probability", grad / (p * (1 - p)))):
        x = torch.from_numpy(x_np).requires_grad_(True)
        coordinator_from_onnx(path, gradient=gradient)(x, torch.full((1,), 8.0)).sum().backward()
        np.testing.assert_allclose(x.grad.numpy(), want, rtol=1e-5, atol=1e-7 * np.abs(want).max())
    with pytest.raises(ValueError, match="convention"):
        coordinator_from_onnx(path, gradient="sigmoid")
