"""The corpus pack: rotation coding, round trip against the prepared cache, samplers from the pack alone."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from models.data.corpus import INDEX_NAME, Corpus, clip_arrays
from models.data.pack import (QUAT_SCALE, ROOT_SCALE, Pack, build_pack, decode_fixed, decode_rotations, encode_fixed,
                              encode_rotations)
from models.data.triplets import TripletConfig, TripletSampler

TRAIN = ("dataset-2_walk_normal_001", "dataset-2_walk_elderly_001", "dataset-2_wave-left-hand_normal_001",
         "dataset-2_wave-right-hand_normal_001", "dataset-2_wave-both-hands_normal_001",
         "dataset-2_raise-up-right-hand_normal_001", "dataset-1_bow_normal_001")
VAL = ("dataset-2_walk_normal_002", "dataset-1_kick_normal_001")
V2 = TripletConfig.from_dict({"source_context_prob": 0.5, "speed_prob": 0.5, "mirror_prob": 0.5})


@pytest.fixture(scope="module")
def prepared(small_clips, tmp_path_factory):
    """A prepared corpus folder (the ``cache/corpus`` format) of the small clips."""
    d = tmp_path_factory.mktemp("corpus")
    clips = {}
    for lab, clip in small_clips:
        np.savez_compressed(d / f"{lab.id}.npz", labels=json.dumps(lab.to_dict()), **clip_arrays(clip))
        clips[lab.id] = {"status": "ok", "labels": lab.to_dict()}
    (d / INDEX_NAME).write_text(json.dumps({"version": "test-1", "clips": clips}))
    return d


@pytest.fixture(scope="module")
def pack_file(prepared, tmp_path_factory):
    out = tmp_path_factory.mktemp("pack") / "corpus.npz"
    report = build_pack(out, corpus_dir=prepared, splits={"train": TRAIN, "val": VAL}, log=lambda _m: None)
    assert report.fk_error_mm < 1.0 and report.style_pairs["train"] > 0
    return out


def test_fixed_point_coding_is_exact_to_the_quantisation_step():
    rng = np.random.default_rng(0)
    q = rng.standard_normal((500, 22, 4))
    q[1:] = q[:1] + 0.05 * np.cumsum(rng.standard_normal((499, 22, 4)), axis=0)   # smooth, with jumps
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    planes = encode_rotations(q)
    assert planes.dtype == np.uint8 and planes.shape == (2, 22, 4, 500)
    back = decode_rotations(planes)
    assert back.dtype == np.float32
    assert np.abs(back - q).max() < 1.2 / QUAT_SCALE          # half a step per component, then renormalised
    root = np.cumsum(rng.uniform(-0.6, 0.6, (500, 3)), axis=0) + [1500.0, 0.9, -800.0]   # far from the origin
    planes = encode_fixed(root, ROOT_SCALE, 4)
    assert planes.shape == (4, 3, 500)
    assert np.abs(decode_fixed(planes, ROOT_SCALE) - root).max() <= 0.5 / ROOT_SCALE + 1e-9
    with pytest.raises(ValueError, match="do not fit"):
        encode_fixed(np.full((3, 1), 40000.0), ROOT_SCALE, 4)


def test_pack_round_trip_matches_the_prepared_corpus(prepared, pack_file):
    pack = Pack(pack_file)
    assert pack.splits == ["train", "val"] and pack.version == "test-1"
    for split, ids in (("train", TRAIN), ("val", VAL)):
        ref, got = Corpus.load(ids, prepared), pack.corpus(split)
        assert got.ids == ref.ids and got.version == ref.version
        assert np.array_equal(got.lengths, ref.lengths) and np.array_equal(got.starts, ref.starts)
        assert np.abs(got.root - ref.root).max() < 1e-5                            # 10 micrometre steps
        assert np.abs(got.rotations - ref.rotations).max() < 1.2 / QUAT_SCALE
        assert np.linalg.norm(got.keypoints - ref.keypoints, axis=-1).max() < 1e-3   # FK, under 1 mm
        assert np.array_equal(got.skeleton.offsets, ref.skeleton.offsets)
        assert [lab.to_dict() for lab in got.labels] == [lab.to_dict() for lab in ref.labels]


def test_samplers_from_the_pack_alone_draw_the_same_triplets(prepared, pack_file, tmp_path, monkeypatch):
    ref = TripletSampler(Corpus.load(TRAIN, prepared), split="train", config=V2)
    expected = [ref.sample(48, np.random.default_rng(seed)) for seed in (0, 1)]
    copy = tmp_path / "only-the-pack.npz"
    shutil.copy(pack_file, copy)

    def no_cache(*_a, **_k):
        raise AssertionError("the pack path read the prepared corpus")
    def no_dtw(*_a, **_k):
        raise AssertionError("a style pair's DTW alignment was computed: it should come with the pack")
    monkeypatch.setattr(Corpus, "load", no_cache)
    monkeypatch.setattr("models.data.triplets.align_onto", no_dtw)
    sampler = Pack(copy).triplet_sampler("train", V2)
    assert sampler.style_pairs and len(sampler._warp_cache) == len({p for v in sampler.style_pairs.values() for p in v})
    for seed, exp in zip((0, 1), expected):
        got = sampler.sample(48, np.random.default_rng(seed))
        for key in ("instruction", "kind", "detail", "source_id", "target_id"):
            assert got[key] == exp[key], key
        for key in ("edited", "original"):
            assert np.abs(got[key] - exp[key]).max() < 1e-3, key           # metres
        np.testing.assert_allclose(got["progress"], exp["progress"], atol=1e-6)
        np.testing.assert_allclose(got["edit_weight"], exp["edit_weight"], atol=1e-6)
        assert (got["parts"] != exp["parts"]).mean() < 0.01   # thresholds on angles: a rare flip at the edge


def test_pack_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="models.data pack"):
        Pack(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", meta=np.array(json.dumps({"format": "something-else"})))
    with pytest.raises(ValueError, match="not a corpus pack"):
        Pack(tmp_path / "other.npz")


def test_pack_carries_the_instruction_table(prepared, tmp_path):
    table = tmp_path / "instructions-x.npz"
    vectors = np.random.default_rng(0).standard_normal((3, 384)).astype(np.float32)
    np.savez(table, texts=np.array(["wave", "walk slowly", "bow"]), vectors=vectors)
    out = build_pack(tmp_path / "p.npz", corpus_dir=prepared, splits={"train": TRAIN[:2], "val": VAL[:1]},
                     text_table=table, log=lambda _m: None)
    texts, got = Pack(out.path).text_table()
    assert texts == ["wave", "walk slowly", "bow"] and got.dtype == np.float32
    np.testing.assert_allclose(got, vectors, rtol=1e-3)          # float16 in the file
