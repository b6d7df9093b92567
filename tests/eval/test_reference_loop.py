"""The reference-style loop (torch eager, 100 DDPM steps, unbatched CFG) on real untrained networks."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models.eval.reference_loop import reference_edit  # noqa: E402
from models.networks import Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig  # noqa: E402
from motionrefit_addon.core.clip import Clip  # noqa: E402
from motionrefit_addon.core.fk import keypoints  # noqa: E402
from motionrefit_addon.core.normalize import Normalizer  # noqa: E402
from motionrefit_addon.core.skeleton import neutral_skeleton  # noqa: E402


@pytest.fixture(scope="module")
def nets():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return (Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2)),
            Coordinator(CoordinatorConfig(d_model=32, n_layers=1, n_heads=2)))


def test_reference_loop_call_counts_and_context(nets):
    den, coord = nets
    kp = keypoints(Clip.rest(17, 10.0, neutral_skeleton()))  # 17 frames -> 2 windows
    norm = Normalizer((-1.0, -0.1, -1.0), (1.0, 2.0, 1.0))
    text = np.random.default_rng(0).normal(size=384).astype(np.float32)
    out, stats = reference_edit(kp, text, den, coord, norm, seed=3)
    assert out.shape == kp.shape and np.isfinite(out).all()
    assert stats["windows"] == 2
    assert stats["denoiser_calls"] == 2 * 100 * 2       # windows x DDPM steps x (cond, uncond)
    assert stats["coordinator_calls"] == 2 * 4           # t = 4..1 per window
    np.testing.assert_allclose(out[:2], kp[:2], atol=1e-5)  # window 0's clean context is the original
    assert np.abs(out[2:] - kp[2:]).max() > 1e-3         # the rest is generated
    again, _ = reference_edit(kp, text, den, coord, norm, seed=3)
    np.testing.assert_array_equal(out, again)


def test_reference_loop_without_coordinator(nets):
    den, _ = nets
    kp = keypoints(Clip.rest(16, 10.0, neutral_skeleton()))
    norm = Normalizer((-1.0, -0.1, -1.0), (1.0, 2.0, 1.0))
    out, stats = reference_edit(kp, np.zeros(384, np.float32), den, None, norm, seed=4)
    assert stats["coordinator_calls"] == 0 and stats["denoiser_calls"] == 200
    other, _ = reference_edit(kp, np.zeros(384, np.float32), den, None, norm, seed=5)
    assert np.abs(other - out).max() > 1e-4  # the seed matters


def test_reference_row_on_a_clip_from_a_checkpoint(tmp_path, nets):
    from models.eval.reference_loop import reference_row
    from models.train import merge_config

    den, coord = nets
    cfg = merge_config({"model": {"d_model": 32, "n_layers": 1, "n_heads": 2},
                        "coordinator": {"d_model": 32, "n_layers": 1, "n_heads": 2}})
    ck = tmp_path / "last.pt"
    torch.save({"config": cfg, "denoiser": den.state_dict(), "coordinator": coord.state_dict(),
                "normalizer": {"lo": [-1.0, -0.1, -1.0], "hi": [1.0, 2.0, 1.0]}, "step": 1}, ck)
    clip = Clip.rest(48, 30.0, neutral_skeleton())  # 1.6 s at 30 fps -> 16 model frames, one window
    row = reference_row(clip, np.zeros(384, np.float32), ck, threads=1)
    assert row["windows"] == 1 and row["denoiser_calls"] == 200 and row["coordinator_calls"] == 4
    assert row["seconds"] > 0 and row["checkpoint"] == str(ck)
