"""Fuzz fixtures: real seed files, and the ``fuzz_long`` marker's opt-in.

Tests marked ``fuzz_long`` are skipped unless the ``-m`` expression names that marker
(``pytest -m fuzz_long tests/fuzz``), so ``make test`` runs only the fast, seeded cases.
"""
from __future__ import annotations

import pytest

from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.bvh import write_bvh
from motionrefit_addon.io.npz import write_npz


def pytest_collection_modifyitems(config, items):
    if "fuzz_long" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="long fuzz run: select it with -m fuzz_long")
    for item in items:
        if "fuzz_long" in item.keywords:
            item.add_marker(skip)


def crop_bvh(text: str, frames: int) -> str:
    """The hierarchy and the first ``frames`` frames of a BVH text."""
    lines = text.splitlines()
    m = lines.index("MOTION")
    return "\n".join(lines[:m + 1] + [f"Frames: {frames}", lines[m + 2]] + lines[m + 3:m + 3 + frames]) + "\n"


@pytest.fixture(scope="session")
def bvh_seeds(tmp_path_factory, request) -> dict[str, str]:
    """Seed texts: a 1 s walk written on the SMPL-X tree, and (when the archives are here) two
    Bandai takes cropped to 12 frames, read under a neutral name as a renamed capture would be."""
    d = tmp_path_factory.mktemp("fuzz-bvh-seeds")
    write_bvh(walk_clip(1.0, 30.0), d / "walk.bvh")
    seeds = {"smplx-walk": (d / "walk.bvh").read_text(encoding="utf-8")}
    from models.data.paths import bandai_archives_dir
    if bandai_archives_dir() is not None:
        files = request.getfixturevalue("bandai_bvh")
        for path in (files[0], files[len(files) // 2]):
            seeds[f"bandai-{path.stem}"] = crop_bvh(path.read_text(encoding="utf-8"), 12)
    return seeds


@pytest.fixture(scope="session")
def npz_seeds(tmp_path_factory) -> dict[str, dict]:
    """Seed arrays: this tool's own .npz of a 1 s walk (Z-up, with offsets) and an AMASS-style
    file (no offsets or up_axis key, SMPL-H 156-wide poses, ``mocap_framerate``)."""
    import numpy as np

    d = tmp_path_factory.mktemp("fuzz-npz-seeds")
    write_npz(walk_clip(1.0, 30.0), d / "walk.npz")
    with np.load(d / "walk.npz") as data:
        own = {k: data[k] for k in data.files}
    amass = {"poses": np.concatenate([own["poses"][:, :66], own["poses"][:, 75:]], axis=1),
             "trans": own["trans"], "mocap_framerate": np.float64(30.0), "betas": np.zeros(16),
             "gender": np.str_("female")}
    return {"own-walk": own, "amass-style": amass}


@pytest.fixture(scope="session")
def tiny_weights():
    """The committed tiny random-weight networks + manifest (read-only: the manifest fuzz copies them)."""
    from pathlib import Path
    folder = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"
    assert (folder / "manifest.json").is_file()
    return folder
