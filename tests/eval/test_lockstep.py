"""Lock-step batching runs the real sampler with real (untrained) networks and matches sequential runs."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models.eval.lockstep import run_lockstep  # noqa: E402
from models.networks import (Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig,  # noqa: E402
                             numpy_coordinator_grad_fn, numpy_denoise_fn)
from motionrefit_addon.core.fk import keypoints  # noqa: E402
from motionrefit_addon.core.clip import Clip  # noqa: E402
from motionrefit_addon.core.normalize import Normalizer  # noqa: E402
from motionrefit_addon.core.sampler import edit_keypoints  # noqa: E402
from motionrefit_addon.core.settings import EditSettings  # noqa: E402
from motionrefit_addon.core.skeleton import neutral_skeleton  # noqa: E402


def _clips(n, frames=16):
    skel = neutral_skeleton()
    rest = keypoints(Clip.rest(frames, 10.0, skel))
    rng = np.random.default_rng(0)
    return [rest + rng.normal(scale=0.02, size=rest.shape) + [rng.uniform(-1, 1), 0, rng.uniform(-1, 1)]
            for _ in range(n)]


def test_lockstep_matches_sequential_sampling():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    den = Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2))
    coord = Coordinator(CoordinatorConfig(d_model=32, n_layers=1, n_heads=2))
    dfn, cfn = numpy_denoise_fn(den), numpy_coordinator_grad_fn(coord)
    norm = Normalizer((-1.0, -0.1, -1.0), (1.0, 2.0, 1.0))
    clips = _clips(5, frames=30)  # two windows each
    texts = np.random.default_rng(1).normal(size=(5, 384)).astype(np.float32)
    kw = dict(steps=6, guidance=2.0, coordinator_strength=0.5, coordinator_steps=2)

    seq = [edit_keypoints(c, t, dfn, cfn, norm, EditSettings(seed=i, **kw)) for i, (c, t) in enumerate(zip(clips, texts))]

    def job(i):
        return lambda get: edit_keypoints(clips[i], texts[i], get("denoise"), get("coord"), norm, EditSettings(seed=i, **kw))

    out, calls = run_lockstep([job(i) for i in range(5)], {"denoise": dfn, "coord": cfn})
    for a, b in zip(seq, out):
        np.testing.assert_allclose(a, b, atol=1e-4)
    assert calls == 2 * (6 + 2)  # per window: one batched denoiser call per step + coordinator steps


def test_lockstep_propagates_errors_without_hanging():
    def bad(*arrays):
        raise RuntimeError("network failed")

    def job(get):
        return get("f")(np.zeros((1, 3)))

    with pytest.raises(RuntimeError, match="network failed"):
        run_lockstep([job, job, job], {"f": bad})
