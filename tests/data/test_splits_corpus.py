"""Splits by take and the incremental corpus cache."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from models.data.corpus import Corpus, bandai_files, prepare
from models.data.labels import parse_stem
from models.data.splits import SPLITS, load_splits, make_splits


def test_committed_splits_cover_every_take_once(bandai_dir):
    splits = load_splits()
    ids = [i for s in SPLITS for i in splits[s]]
    assert len(ids) == len(set(ids))
    stems = {p.stem for p in bandai_files(bandai_dir)}
    assert set(ids) == stems
    assert splits == make_splits([parse_stem(s) for s in stems])  # the file is up to date and deterministic


def test_splits_are_stratified(bandai_dir):
    splits = load_splits()
    labels = [parse_stem(s) for s in sum(splits.values(), [])]
    where = {i: s for s, ids in splits.items() for i in ids}
    cells = {}
    for lab in labels:
        cells.setdefault(lab.cell, set()).add(where[lab.id])
    for cell, got in cells.items():
        if cell[0] == "dataset-2":
            assert got == set(SPLITS), cell
    assert sum(1 for i in splits["test"] if i.startswith("dataset-1_walk_")) == 15
    assert not any(i.startswith("dataset-1") for i in splits["val"])


def test_parse_stem_refuses_other_names():
    with pytest.raises(ValueError, match="dataset-N_content_style_NNN"):
        parse_stem("walk_normal_001")


def test_prepare_is_incremental_and_reports_short_clips(bandai_dir, tmp_path):
    files = [bandai_dir / "dataset-2" / "data" / f"{s}.bvh" for s in
             ("dataset-2_walk_normal_001", "dataset-2_wave-left-hand_active_011")]  # the second has 19 frames
    first = prepare(bandai_dir, tmp_path, processes=1, files=files, progress=False)
    assert first.ok == ["dataset-2_walk_normal_001"]
    assert "too short" in first.skipped["dataset-2_wave-left-hand_active_011"]
    with np.load(tmp_path / "dataset-2_walk_normal_001.npz") as z:
        assert z["rotations_30"].shape[1:] == (55, 4) and z["keypoints_10"].shape[1:] == (28, 3)
        assert abs(len(z["root_10"]) - (len(z["root_30"]) - 1) / 3 - 1) < 1
        assert json.loads(str(z["labels"]))["content"] == "walk"
    again = prepare(bandai_dir, tmp_path, processes=1, files=files, progress=False)
    assert again.rebuilt == []
    st = files[0].stat()
    os.utime(files[0], ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    try:
        third = prepare(bandai_dir, tmp_path, processes=2, files=files, progress=False)
    finally:
        os.utime(files[0], ns=(st.st_atime_ns, st.st_mtime_ns))
    assert third.rebuilt == ["dataset-2_walk_normal_001"]
    corpus = Corpus.load(corpus_dir=tmp_path)
    assert corpus.ids == ["dataset-2_walk_normal_001"] and corpus.keypoints.shape[1:] == (28, 3)
