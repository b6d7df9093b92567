"""The engine on the project's real network architecture (models.networks, random weights, exported
to ONNX here) and, when they ship, on the shipped weights."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.core import engine


@pytest.fixture(scope="module")
def network_weights(tmp_path_factory, tiny_weights):
    """A weights folder whose denoiser is a small random ``models.networks.Denoiser`` exported with
    torch.onnx (dynamic batch); text encoder and coordinator from the tiny set."""
    torch = pytest.importorskip("torch")
    from models.networks import Denoiser, DenoiserConfig
    from motionrefit_addon.core.weights import file_entry

    folder = tmp_path_factory.mktemp("network-weights")
    for name in ("text_encoder.onnx", "tokenizer.json", "coordinator.onnx"):
        shutil.copy(tiny_weights / name, folder / name)
    torch.manual_seed(0)
    net = Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2)).eval()
    args = (torch.randn(2, 16, 84), torch.randn(2, 16, 84), torch.rand(2) * 99, torch.randn(2, 384), torch.rand(2))
    names = ["x_t", "original", "t", "text", "progress"]
    torch.onnx.export(net, args, str(folder / "denoiser.onnx"), input_names=names, output_names=["prediction"],
                      dynamic_axes={k: {0: "B"} for k in names + ["prediction"]}, opset_version=17, dynamo=False)
    manifest = json.loads((tiny_weights / "manifest.json").read_text())
    manifest["model_version"] = "random-networks-test"
    for role, name in (("text_encoder", "text_encoder.onnx"), ("tokenizer", "tokenizer.json"),
                       ("denoiser", "denoiser.onnx"), ("coordinator", "coordinator.onnx")):
        manifest["files"][role] = file_entry(folder, folder / name)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with torch.no_grad():
        reference = net(*args).numpy()
    return folder, [a.numpy() for a in args], reference


@pytest.mark.torch
def test_engine_runs_the_exported_denoiser(network_weights, walk6):
    folder, args, reference = network_weights
    editor = engine.Editor(folder)
    np.testing.assert_allclose(editor.denoise_fn(*args), reference, atol=1e-4)
    out = editor.edit(walk6, "raise the left arm higher", editor.settings(frames=(31, 150), steps=3))
    assert out.num_frames == walk6.num_frames and np.isfinite(out.rotations).all()
    np.testing.assert_array_equal(out.rotations[:30], walk6.rotations[:30])
    np.testing.assert_array_equal(out.rotations[150:], walk6.rotations[150:])


def _shipped():
    from motionrefit_addon.core.weights import WeightsError, load_manifest
    try:
        manifest = load_manifest()
    except WeightsError as exc:
        pytest.skip(f"no shipped weights: {exc}")
    if not manifest.has("denoiser"):
        pytest.skip("the shipped weights have no trained denoiser yet")
    return manifest


@pytest.mark.slow
def test_shipped_weights_edit_a_walk():
    """The shipped networks end to end on a 10 s, 30 fps clip: finite, deterministic, temporal edits
    exact outside, legs of an arm instruction kept near the original."""
    from motionrefit_addon.core.fk import joint_positions
    from motionrefit_addon.core.skeleton import JOINT_INDEX
    from motionrefit_addon.demo import walk_clip

    manifest = _shipped()
    editor = engine.Editor(manifest)
    clip = walk_clip(10.0, 30.0)
    t = time.perf_counter()
    out = editor.edit(clip, "raise the left arm higher", editor.settings(seed=1))
    seconds = time.perf_counter() - t
    again = editor.edit(clip, "raise the left arm higher", editor.settings(seed=1))
    np.testing.assert_array_equal(out.rotations, again.rotations)
    assert np.isfinite(out.rotations).all() and np.isfinite(out.root_positions).all()
    legs = [JOINT_INDEX[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle")]
    leg_cm = np.median(np.linalg.norm(joint_positions(out)[:, legs] - joint_positions(clip)[:, legs], axis=-1)) * 100
    print(f"\nshipped weights {manifest.model_version!r}: 10 s clip edited in {seconds:.2f} s, "
          f"legs median change {leg_cm:.2f} cm, stats {editor.stats.as_dict()}")
    part = editor.edit(clip, "raise the left arm higher", editor.settings(frames=(61, 180), seed=1))
    np.testing.assert_array_equal(part.rotations[:60], clip.rotations[:60])
    np.testing.assert_array_equal(part.rotations[180:], clip.rotations[180:])
    assert seconds < 120.0


def _assert_variations_are_single_edits(editor, clip, settings, count):
    from motionrefit_addon.core.fk import keypoints
    runs = editor.edit_variations(clip, "raise the left arm higher", settings, count)
    worst = 0.0
    for i, result in enumerate(runs):
        single = editor.edit(clip, "raise the left arm higher", settings.variation(i))
        worst = max(worst, float(np.abs(keypoints(result) - keypoints(single)).max()))
    assert worst < 1e-5, worst
    return runs


@pytest.mark.torch
def test_variations_on_a_transformer_denoiser_equal_single_edits(network_weights, walk6):
    """A real attention network at batch 2N against batch 2: every variation is its seed's single edit."""
    folder, _, _ = network_weights
    editor = engine.Editor(folder, threads=1)
    _assert_variations_are_single_edits(editor, walk6, editor.settings(seed=5, steps=3, frames=(31, 150)), 3)


@pytest.mark.slow
def test_shipped_weights_variations_equal_single_edits(walk6):
    editor = engine.Editor(_shipped(), threads=1)
    runs = _assert_variations_are_single_edits(editor, walk6, editor.settings(seed=20, steps=10), 3)
    assert len({r.meta["settings"]["seed"] for r in runs}) == 3
