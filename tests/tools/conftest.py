"""Fixtures of the tools tests: the committed tiny random-weight networks (tests/engine/data/tiny_weights)."""
from __future__ import annotations

from pathlib import Path

import pytest

TINY = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"


@pytest.fixture(scope="session")
def tiny_weights() -> Path:
    return TINY
