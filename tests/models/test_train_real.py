"""Training on the real pieces: the Bandai corpus samplers, the committed normaliser and the shipped
text encoder (skipped until ``python -m models.data prepare`` and the text weights exist)."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.torch, pytest.mark.slow]

from models import train as T  # noqa: E402
from models.data.paths import CACHE  # noqa: E402

REPO = T.REPO


def _require_real_data():
    if not (CACHE / "corpus" / "index.json").is_file():
        pytest.skip("no prepared corpus: run `python -m models.data prepare`")
    if not (REPO / "models" / "data" / "normalizer.json").is_file():
        pytest.skip("models/data/normalizer.json not committed yet")
    try:
        from motionrefit_addon.core.weights import load_manifest
        load_manifest()
    except Exception as exc:  # noqa: BLE001 - any missing/invalid weights means: not shipped yet
        pytest.skip(f"shipped text encoder not available: {exc}")


def test_real_samplers_motioncutmix_switch_and_two_training_steps(tmp_path):
    _require_real_data()
    cfg = T.load_config(REPO / "models" / "configs" / "tiny.json")
    cfg["data"]["fixed_pairs_only"] = True
    data = T.real_training_data(cfg)
    assert set(data.triplets.kinds) == {"body_part", "style"}           # MotionCutMix off: real pairs only
    batch = data.triplets.sample(8, np.random.default_rng(0))
    feats = data.normalizer.encode(batch["edited"])
    assert feats.shape == (8, 16, 84) and np.abs(feats).max() < 1.5
    cfg["train"].update(max_steps=2, batch_size=8, coordinator_batch_size=8, val_size=8)
    state = T.train(cfg, tmp_path, data=data, log=lambda m: None)
    assert state["step"] == 2 and np.isfinite(state["history"][-1]["val_x0_mse"])
