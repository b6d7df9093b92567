"""io/formats.py: the {suffix: writer} registry of the bpy-free output formats."""
from __future__ import annotations

import numpy as np
import pytest

from motionrefit_addon.cli import OUTPUT_SUFFIXES
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.bvh import bvh_to_clip, read_bvh
from motionrefit_addon.io.formats import WRITERS, register_writer, write_clip, writer_for
from motionrefit_addon.io.npz import read_npz


def test_known_suffixes_and_the_cli_outputs():
    assert set(WRITERS) == {".usd", ".usda", ".usdc", ".bvh", ".npz"}
    assert set(OUTPUT_SUFFIXES) == set(WRITERS) | {".blend"}
    with pytest.raises(ValueError, match=r"'x\.fbx': unsupported output type; use one of \.usd"):
        writer_for("x.fbx")
    assert writer_for("A.BVH") is WRITERS[".bvh"]


def test_writers_write_atomically_by_suffix(tmp_path):
    clip = walk_clip(1.0, 30.0)
    assert write_clip(clip, tmp_path / "a.npz") == tmp_path / "a.npz"
    np.testing.assert_allclose(read_npz(tmp_path / "a.npz").root_positions, clip.root_positions, atol=1e-9)
    write_clip(clip, tmp_path / "a.bvh")
    assert bvh_to_clip(read_bvh(tmp_path / "a.bvh")).num_frames == clip.num_frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bvh", "a.npz"]          # no temporary files


def test_a_new_format_is_one_registration(tmp_path):
    seen = []

    @register_writer(".probe")
    def _probe(clip, path):
        seen.append(clip.num_frames)
        path.write_text("ok")
        return path

    try:
        write_clip(walk_clip(1.0, 30.0), tmp_path / "x.PROBE")
        assert seen == [31] and (tmp_path / "x.PROBE").read_text() == "ok"
    finally:
        WRITERS.pop(".probe")


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_outputs_get_the_permissions_of_the_umask(tmp_path, umask):
    """Every writer's file gets ``0666 & ~umask`` like any program's files (a ``mkstemp`` temporary file
    moved into place would keep 0600); the .blend and the mesh export: tests/ui/test_panel.py."""
    import importlib.util
    import os
    suffixes = [s for s in WRITERS if s in (".npz", ".bvh") or importlib.util.find_spec("pxr") is not None]
    clip = walk_clip(1.0, 30.0)
    old = os.umask(umask)
    try:
        written = [write_clip(clip, tmp_path / f"a{s}") for s in suffixes]
    finally:
        os.umask(old)
    assert {p.suffix: oct(p.stat().st_mode & 0o777) for p in written} == {s: oct(0o666 & ~umask) for s in suffixes}
