"""Fixtures for the core tests: a few varied Bandai takes, picked by content/style."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def bandai_takes(bandai_bvh):
    """``bandai_takes(prefixes) -> list[Path]``: the first take of each ``dataset-N_<content>_<style>``
    prefix present in the team's copy (some takes are held out as an evaluation set)."""

    def pick(prefixes):
        found = []
        for prefix in prefixes:
            hits = [p for p in bandai_bvh if p.stem.startswith(prefix + "_")]
            if hits:
                found.append(hits[0])
        return found

    return pick
