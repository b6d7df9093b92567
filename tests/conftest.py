"""Shared test fixtures.

* Blender's user folders point into a temporary directory before ``bpy`` is imported, so
  tests never touch a real profile.
* ``bandai_dir``: the Bandai Namco archives from ``../shared/data/bandai-namco`` unpacked
  (once) into the ignored ``cache/`` folder; tests using it are skipped when the archives
  are absent.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

_blender_home = tempfile.mkdtemp(prefix="motionrefit-blender-user-")
os.environ.setdefault("BLENDER_USER_RESOURCES", _blender_home)

from models.data.paths import bandai_archives_dir, ensure_bandai_unpacked  # noqa: E402


@pytest.fixture(scope="session")
def bandai_dir() -> Path:
    """Folder holding ``dataset-1/`` and ``dataset-2/`` (unpacked BVH + JSON)."""
    if bandai_archives_dir() is None:
        pytest.skip("Bandai Namco archives not found (../shared/data/bandai-namco)")
    return ensure_bandai_unpacked()


@pytest.fixture(scope="session")
def bandai_bvh(bandai_dir) -> list[Path]:
    """All unpacked Bandai BVH files, sorted."""
    return sorted(bandai_dir.glob("dataset-*/data/*.bvh"))
