"""Fixtures for the evaluation tests: the add-on's real normaliser and schedule, and a "model" that is a plain
numpy function (so the sampler, lock-step batching and scoring run for real without trained weights)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from motionrefit_addon.core.normalize import FEATURES
from tests.data.conftest import small_clips, small_corpus  # noqa: F401  (real Bandai clips, retargeted)


@pytest.fixture(scope="session")
def shipped_constants():
    from motionrefit_addon.core.diffusion import NoiseSchedule
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.weights import DEFAULT_FOLDER

    const = json.loads((DEFAULT_FOLDER / "manifest.json").read_text())["constants"]
    diffusion = dict(const["diffusion"])
    prediction = diffusion.pop("prediction", "x0")
    return Normalizer.from_dict(const["normalizer"]), NoiseSchedule.from_dict(diffusion), prediction


def copy_source_networks(shipped_constants, pelvis_drift: float = 0.0):
    """:class:`models.eval.harness.Networks` whose denoiser predicts the source window itself (x0), plus
    ``pelvis_drift`` feature units on the pelvis's forward channel per frame: a model that changes nothing,
    or one that only drifts the root."""
    from models.eval.harness import Networks
    from motionrefit_addon.core.schedulers import DDIMScheduler
    from motionrefit_addon.core.settings import EditSettings

    normalizer, schedule, prediction = shipped_constants
    ramp = np.arange(16, dtype=np.float32)[:, None] * pelvis_drift

    def denoise(x_t, original, t, text, progress):
        out = np.array(original, dtype=np.float32)
        out[..., 2:3] += ramp
        return out

    assert prediction == "x0" and FEATURES == 84
    return Networks("copy", denoise, None, normalizer, DDIMScheduler(schedule), prediction,
                    EditSettings(steps=3, guidance=0.0, coordinator_steps=1, coordinator_strength=0.0))
