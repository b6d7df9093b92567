"""Fixtures for the exporter tests: a tiny random training checkpoint in the models.train format and
a scratch copy of the shipped weights folder."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "motionrefit_addon" / "weights"
#: the tiny checkpoint's normaliser: the pelvis-relative layout with one range per channel, as shipped
TINY_NORMALIZER = {"kind": "root_relative_minmax", "lo": [-1.0 - 0.01 * i for i in range(84)],
                   "hi": [1.0 + 0.02 * i for i in range(84)]}


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """``DIR`` with ``last.pt``: tiny random Denoiser/Coordinator saved by models.train.save_checkpoint."""
    torch = pytest.importorskip("torch")
    from models.networks import Coordinator, Denoiser
    from models.train import coordinator_config, denoiser_config, merge_config, save_checkpoint

    cfg = merge_config({"model": {"d_model": 32, "n_layers": 1, "n_heads": 2},
                        "coordinator": {"d_model": 16, "n_layers": 1, "n_heads": 2}})
    torch.manual_seed(0)
    den, coord = Denoiser(denoiser_config(cfg)), Coordinator(coordinator_config(cfg))
    with torch.no_grad():  # larger than the init so the outputs and gradients are not tiny
        for p in list(den.parameters()) + list(coord.parameters()):
            p.add_(0.1 * torch.randn_like(p))
    out = tmp_path_factory.mktemp("tiny-checkpoint")
    save_checkpoint({"config": cfg, "denoiser": den.state_dict(), "coordinator": coord.state_dict(),
                     "normalizer": TINY_NORMALIZER, "step": 7}, out)
    return out


@pytest.fixture()
def weights_copy(tmp_path) -> Path:
    """A scratch copy of the shipped weights folder (safe to tamper with)."""
    folder = tmp_path / "weights"
    shutil.copytree(SHIPPED, folder)
    return folder
