"""Fixtures for the data tests: a handful of real Bandai clips retargeted in-process."""
from __future__ import annotations

import pytest

SMALL_CORPUS = (
    "dataset-2_walk_normal_001", "dataset-2_walk_normal_002", "dataset-2_walk_elderly_001",
    "dataset-2_wave-left-hand_normal_001", "dataset-2_wave-right-hand_normal_001",
    "dataset-2_wave-both-hands_normal_001", "dataset-2_raise-up-right-hand_normal_001",
    "dataset-1_bow_normal_001", "dataset-1_kick_normal_001",
)


@pytest.fixture(scope="session")
def small_clips(bandai_dir):
    """``[(ClipLabels, Clip at 30 fps)]`` for :data:`SMALL_CORPUS` (real retargeting)."""
    from models.data.labels import parse_stem
    from motionrefit_addon.io.bandai import load_bandai_clip
    from motionrefit_addon.core.skeleton import neutral_skeleton
    out = []
    for stem in SMALL_CORPUS:
        path = bandai_dir / stem.split("_")[0] / "data" / f"{stem}.bvh"
        out.append((parse_stem(stem, str(path.relative_to(bandai_dir))), load_bandai_clip(path, skeleton=neutral_skeleton())))
    return out


@pytest.fixture(scope="session")
def small_corpus(small_clips):
    from models.data.corpus import Corpus
    return Corpus.from_clips(small_clips)


@pytest.fixture(scope="session")
def clip_by_id(small_clips):
    return {lab.id: clip for lab, clip in small_clips}
