"""Fixtures of the engine/CLI tests: the committed tiny random-weight networks, demo clips."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

TINY = Path(__file__).resolve().parent / "data" / "tiny_weights"


@pytest.fixture(scope="session")
def tiny_weights() -> Path:
    """Folder with tiny random-weight ONNX networks + manifest (read-only: copy before altering)."""
    assert (TINY / "manifest.json").is_file(), "run: python tests/engine/tiny_weights.py tests/engine/data/tiny_weights"
    return TINY


@pytest.fixture
def tiny_weights_copy(tmp_path, tiny_weights) -> Path:
    """A writable copy of the tiny weights (for tampering tests)."""
    dst = tmp_path / "weights"
    shutil.copytree(tiny_weights, dst)
    return dst


@pytest.fixture(scope="session")
def walk6():
    """A 6 s, 30 fps procedural walk on the neutral skeleton, frames 1..181."""
    from motionrefit_addon.demo import walk_clip
    return walk_clip(6.0, 30.0)
