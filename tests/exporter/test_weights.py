"""core/weights.py: manifest schema, sha256/size verification and load failures, on copies of the
real shipped files (no torch)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from motionrefit_addon.core.text import TextEncoder
from motionrefit_addon.core.weights import (DEFAULT_FOLDER, WeightsError, file_entry, load_manifest,
                                            open_session)


def test_shipped_manifest_verifies_and_names_the_roles():
    manifest = load_manifest()
    assert manifest.folder == DEFAULT_FOLDER
    assert {"text_encoder", "tokenizer"} <= set(manifest.files)
    c = manifest.constants
    assert (c["fps"], c["window"], c["context"], c["text_dim"]) == (10, 16, 2, 384)
    assert len(c["keypoints"]) == 28 and c["feature_layout"] == "joint-major xyz"
    total = sum(f.bytes for f in manifest.files.values())
    # the shipped weights stay under about 60 MB; a folder without a denoiser must leave room for one
    budget = 60e6 if "denoiser" in manifest.files else 60e6 - 15e6
    assert total <= budget, f"weights folder {total / 1e6:.1f} MB is over its {budget / 1e6:.0f} MB budget"


def test_tampered_file_is_refused_with_its_name(weights_copy):
    target = weights_copy / "tokenizer.json"
    data = bytearray(target.read_bytes())
    data[100] ^= 0x01                      # same size, one bit changed
    target.write_bytes(bytes(data))
    with pytest.raises(WeightsError) as info:
        load_manifest(weights_copy)
    msg = str(info.value)
    assert "tokenizer.json" in msg and "hash mismatch" in msg
    assert "python -m exporter" in msg and "Reinstall" in msg
    assert info.value.path == target


def test_truncated_and_missing_files(weights_copy):
    onnx_path = weights_copy / "text_encoder.onnx"
    onnx_path.write_bytes(onnx_path.read_bytes()[:1000])
    with pytest.raises(WeightsError, match="text_encoder.onnx has a size mismatch"):
        load_manifest(weights_copy)
    onnx_path.unlink()
    with pytest.raises(WeightsError, match="text_encoder.onnx is missing"):
        load_manifest(weights_copy)
    (weights_copy / "manifest.json").unlink()
    with pytest.raises(WeightsError, match="manifest.json is missing"):
        load_manifest(weights_copy)


def test_corrupt_onnx_with_a_matching_manifest_fails_to_load(weights_copy):
    """A corrupt file whose hash was (wrongly) recorded passes the hash check but must still raise
    WeightsError, not an onnxruntime exception, when the session is created."""
    onnx_path = weights_copy / "text_encoder.onnx"
    data = bytearray(onnx_path.read_bytes())
    data[: len(data) // 2] = bytes(len(data) // 2)    # zero the first half
    onnx_path.write_bytes(bytes(data))
    manifest = json.loads((weights_copy / "manifest.json").read_text())
    manifest["files"]["text_encoder"] = file_entry(weights_copy, onnx_path)
    (weights_copy / "manifest.json").write_text(json.dumps(manifest))
    loaded = load_manifest(weights_copy)
    with pytest.raises(WeightsError, match="text_encoder.onnx does not load"):
        TextEncoder.from_manifest(loaded)
    with pytest.raises(WeightsError, match="does not load"):
        open_session(onnx_path)


def test_invalid_manifests(weights_copy):
    path = weights_copy / "manifest.json"
    good = json.loads(path.read_text())
    path.write_text("{not json")
    with pytest.raises(WeightsError, match="manifest.json is unreadable"):
        load_manifest(weights_copy)
    for change, needle in (({"format_version": 99}, "format_version"),
                           ({"files": {k: v for k, v in good["files"].items() if k != "tokenizer"}}, "tokenizer"),
                           ({"files": {**good["files"], "vocoder": good["files"]["tokenizer"]}}, "vocoder"),
                           ({"files": {**good["files"], "denoiser": good["files"]["tokenizer"]},
                             "constants": {**good["constants"], "normalizer": None}}, "normalizer")):
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(WeightsError, match=needle):
            load_manifest(weights_copy)
    escaping = {**good, "files": {**good["files"], "tokenizer": {**good["files"]["tokenizer"], "path": "../x.json"}}}
    path.write_text(json.dumps(escaping))
    with pytest.raises(WeightsError, match="inside the folder"):
        load_manifest(weights_copy)


def test_unverified_load_skips_hashing_and_absent_roles_are_named(weights_copy):
    path = weights_copy / "manifest.json"
    data = json.loads(path.read_text())
    data["files"] = {k: v for k, v in data["files"].items() if k in ("text_encoder", "tokenizer")}
    path.write_text(json.dumps(data))
    (weights_copy / "tokenizer.json").write_text("{}")
    manifest = load_manifest(weights_copy, verify=False)
    assert manifest.path("tokenizer").name == "tokenizer.json"
    assert not manifest.has("denoiser")
    with pytest.raises(WeightsError, match="role 'denoiser' is not shipped"):
        manifest.path("denoiser")


def test_text_encoder_from_shipped_manifest():
    enc = TextEncoder.from_manifest(load_manifest())
    emb = enc.embed(["wave with the right hand", "raise the left arm", "walk like a zombie"])
    assert emb.shape == (3, 384) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)


def test_a_network_that_is_not_a_text_encoder_is_refused():
    other = DEFAULT_FOLDER.parents[1] / "tests" / "engine" / "data" / "tiny_weights" / "denoiser.onnx"
    if not other.is_file():
        pytest.skip("tests/engine/data/tiny_weights/denoiser.onnx not present")
    with pytest.raises(WeightsError, match="denoiser.onnx is not a text encoder"):
        TextEncoder(other, DEFAULT_FOLDER / "tokenizer.json")
    with pytest.raises(WeightsError, match="denoiser.onnx does not load: tokenizers"):
        TextEncoder(DEFAULT_FOLDER / "text_encoder.onnx", other)


def test_exporter_defaults_changes_a_default_and_records_why(weights_copy, capsys):
    """``python -m exporter defaults``: the new default is what the add-on reads, the files' hashes stay, the
    change and its reason are in the manifest; unknown keys, bad values and no reason change nothing."""
    from exporter.__main__ import main
    from motionrefit_addon.core.engine import Editor

    before = load_manifest(weights_copy)
    raw = (weights_copy / "manifest.json").read_text()
    for bad in (["--set", "guidance=-1", "--why", "x"], ["--set", "guideance=1.5", "--why", "x"],
                ["--set", "guidance=1.5", "--why", " "]):
        with pytest.raises(SystemExit):
            main(["defaults", "--weights", str(weights_copy), *bad])
        assert (weights_copy / "manifest.json").read_text() == raw
    was = before.sampler_defaults["guidance"]
    assert main(["defaults", "--weights", str(weights_copy), "--set", "guidance=1.25", "--why", "measured"]) == 0
    after = load_manifest(weights_copy)                           # verifies every file's sha256 again
    assert after.sampler_defaults == {**before.sampler_defaults, "guidance": 1.25}
    assert {r: e.sha256 for r, e in after.files.items()} == {r: e.sha256 for r, e in before.files.items()}
    assert after.export["sampler_defaults_changes"][-1] == {"set": {"guidance": 1.25}, "was": {"guidance": was},
                                                            "why": "measured"}
    assert Editor(after, threads=1, text=False).default_settings.guidance == 1.25
    assert "1.25" in capsys.readouterr().out
    from exporter.manifest import update_manifest             # a new denoiser's export brings its own defaults
    update_manifest(weights_copy, {}, sampler_defaults={"steps": 25, "guidance": 2.0}, replace_sampler_defaults=True)
    fresh = load_manifest(weights_copy)
    assert fresh.sampler_defaults == {"steps": 25, "guidance": 2.0} and "sampler_defaults_changes" not in fresh.export
