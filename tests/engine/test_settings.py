"""EditSettings: built once, checked once (clear messages naming the setting), stored whole; root guidance;
the same seed gives the bytes the code gave before the settings redesign."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.core import engine
from motionrefit_addon.core.errors import FrameRangeError, SettingsError
from motionrefit_addon.core.sampler import ROOT_CHANNELS, edit_keypoints, guidance_weights
from motionrefit_addon.core.settings import EditSettings
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.npz import write_npz

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "golden_tiny_edits.npz"


@pytest.fixture(scope="module")
def editor(tiny_weights):
    return engine.get_editor(tiny_weights)


@pytest.fixture
def walk_npz(tmp_path):
    path = tmp_path / "walk.npz"
    write_npz(walk_clip(3.0, 30.0), path)
    return path


# ------------------------------------------------------------------------------- the value
def test_defaults_come_from_the_manifest_and_overrides_sit_on_top(editor):
    d = editor.default_settings
    assert (d.steps, d.guidance, d.coordinator_strength, d.coordinator_steps) == (4, 2.0, 0.1, 2)  # tiny manifest
    s = editor.settings(seed=3, guidance=None, frames=(10, 40))
    assert (s.seed, s.guidance, s.frames, s.steps) == (3, 2.0, (10, 40), 4)
    assert EditSettings.from_dict(s.as_dict()) == s
    assert json.loads(json.dumps(s.as_dict())) == s.as_dict()
    with pytest.raises(Exception):
        s.seed = 4                                                # frozen


@pytest.mark.parametrize("fields,name,needle", [
    ({"guidance": float("nan")}, "guidance", "guidance must be a finite number, got nan"),
    ({"guidance": math.inf}, "guidance", "guidance must be a finite number, got inf"),
    ({"guidance": "nan"}, "guidance", "guidance must be a number, got the text 'nan'"),
    ({"coordinator_strength": float("nan")}, "coordinator_strength", "coordinator_strength must be a finite number"),
    ({"coordinator_strength": -1e9}, "coordinator_strength", "coordinator_strength must be at least 0, got -1e+09"),
    ({"root_guidance": -1.0}, "root_guidance", "root_guidance must be at least 0"),
    ({"seed": 1.5}, "seed", "seed must be a whole number, got float 1.5"),
    ({"seed": -1}, "seed", "seed must be at least 0"),
    ({"seed": True}, "seed", "seed must be a whole number"),
    ({"steps": 0}, "steps", "steps must be at least 1, got 0"),
    ({"coordinator_steps": 2.5}, "coordinator_steps", "whole number"),
    ({"clean_feet": "yes"}, "clean_feet", "clean_feet must be true or false"),
    ({"frames": (50, 10)}, "frames", "is reversed"),
    ({"frames": (1.5, 9)}, "frames", "pair of whole frame numbers"),
    ({"frames": 5}, "frames", "pair of whole frame numbers"),
])
def test_bad_settings_are_refused_where_they_enter(fields, name, needle):
    with pytest.raises(SettingsError) as info:
        EditSettings(**fields)
    assert info.value.name == name and needle in str(info.value)
    assert isinstance(info.value, engine.EditError)


def test_whole_floats_are_whole_numbers():
    assert EditSettings(seed=3.0, steps=10.0).seed == 3 and isinstance(EditSettings(seed=3.0).seed, int)


def test_validate_against_the_clip(editor):
    clip = walk_clip(3.0, 30.0)                                     # frames 1..91
    assert editor.settings(frames=(11, 41)).validate(clip) == (10, 40)
    assert editor.settings().validate(clip) is None
    with pytest.raises(FrameRangeError, match="outside the clip, which has frames 1..91"):
        editor.settings(frames=(-50, -10)).validate(clip)
    with pytest.raises(SettingsError, match="steps must be between 1 and 100 for these weights"):
        editor.settings(steps=101)


def test_bad_manifest_defaults_name_the_manifest(tiny_weights_copy, walk6):
    path = tiny_weights_copy / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["sampler_defaults"]["guidance"] = "strong"
    path.write_text(json.dumps(manifest))
    with pytest.raises(engine.WeightsUnavailableError, match=r"manifest.json: .*sampler_defaults are invalid: "
                                                              r"guidance must be a number"):
        engine.Editor(tiny_weights_copy)


def test_manifest_with_negative_diffusion_steps(tiny_weights_copy):
    path = tiny_weights_copy / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["constants"]["diffusion"]["num_steps"] = -5
    path.write_text(json.dumps(manifest))
    with pytest.raises(engine.WeightsUnavailableError) as info:
        engine.Editor(tiny_weights_copy)
    message = str(info.value)
    assert "manifest.json: invalid constants" in message and "num_steps must be a whole number of at least 1, got -5" in message
    assert run(["edit", "x.npz", "-i", "raise", "-o", "y.npz", "--weights", str(tiny_weights_copy)]) == 1


def test_the_result_holds_the_settings_whole(editor, walk6):
    settings = editor.settings(seed=2, frames=(20, 150), keep_root_path=True, root_guidance=1.0)
    out = editor.edit(walk6, "raise the left arm higher", settings)
    assert out.meta["settings"] == settings.as_dict()
    assert EditSettings.from_dict(out.meta["settings"]) == settings


def test_editor_refuses_anything_but_edit_settings(editor, walk6):
    with pytest.raises(TypeError, match="EditSettings"):
        editor.edit(walk6, "raise the left arm", {"seed": 3})


# ---------------------------------------------------------------------------- byte identity
def test_same_seed_gives_the_edits_of_the_code_before_the_redesign(editor):
    """``golden_tiny_edits.npz`` was written by the engine before EditSettings existed (commit 58fa234:
    ``engine.edit(clip, text, frames, weights=tiny, **kw)``) on a 2 s, 30 fps walk; those edits locked no body
    part (``affect="whole_body"``: the default since is Auto). The same code gives them to rounding (1e-12), not
    always to the byte: numpy picks its SIMD kernels by CPU, and numpy 2 (Blender 5.1+) sums and multiplies in
    another order in places. With numpy 1.26 the edits matched the golden to the byte on the project's earlier
    machines and differ by about 2e-14 on an AVX2 machine without AVX-512. On one machine the same seed gives
    the same bytes, every time."""
    golden = np.load(GOLDEN)
    clip = walk_clip(2.0, 30.0)
    cases = {"default": {}, "range_coord": dict(frames=(10, 50), seed=3, steps=6, guidance=0.5,
                                                coordinator_strength=2.0, keep_root_path=True),
             "no_feet": dict(seed=11, clean_feet=False, steps=5, guidance=3.0)}
    for name, kw in cases.items():
        settings = editor.settings(affect="whole_body", **kw)
        out = editor.edit(clip, "raise the left arm higher", settings)
        np.testing.assert_allclose(out.rotations, golden[f"{name}_rotations"], rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(out.root_positions, golden[f"{name}_root"], rtol=0, atol=1e-12, err_msg=name)
        again = editor.edit(clip, "raise the left arm higher", settings)
        np.testing.assert_array_equal(again.rotations, out.rotations, err_msg=name)
        np.testing.assert_array_equal(again.root_positions, out.root_positions, err_msg=name)


# ---------------------------------------------------------------------------- root guidance
def test_root_guidance_equal_to_guidance_is_byte_identical(editor, walk6):
    whole = dict(seed=5, guidance=2.0, affect="whole_body")      # Auto would hold the root of an arm edit
    plain = editor.edit(walk6, "raise the left arm", editor.settings(**whole))
    same = editor.edit(walk6, "raise the left arm", editor.settings(root_guidance=2.0, **whole))
    other = editor.edit(walk6, "raise the left arm", editor.settings(root_guidance=0.5, **whole))
    np.testing.assert_array_equal(plain.rotations, same.rotations)
    np.testing.assert_array_equal(plain.root_positions, same.root_positions)
    assert not np.array_equal(plain.root_positions, other.root_positions)


def test_root_guidance_zero_is_the_conditional_pass_on_the_root_channels():
    """With ``root_guidance = 0`` the 3 pelvis channels get the conditional prediction, the other 81
    ``cond + guidance (cond - uncond)``: the same as a network that returns that mix in both rows, unguided."""
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.fk import keypoints

    rng = np.random.default_rng(0)
    w_c, w_u = rng.normal(size=(2, 84, 84)) * 0.05

    def two_rows(x_t, original, t, text, progress):
        return np.stack([np.tanh(x_t[0] @ w_c), np.tanh(x_t[1] @ w_u)]).astype(np.float32)

    def premixed(x_t, original, t, text, progress):
        out = two_rows(x_t, original, t, text, progress).astype(np.float64)
        mixed = out[0].copy()
        mixed[:, ROOT_CHANNELS:] = out[0][:, ROOT_CHANNELS:] + 1.5 * (out[0][:, ROOT_CHANNELS:] - out[1][:, ROOT_CHANNELS:])
        return np.stack([mixed, mixed])

    kp = keypoints(walk_clip(2.0, 10.0))
    norm = Normalizer((-1.5, -0.2, -1.5), (1.5, 2.2, 2.5))
    text = rng.normal(size=384).astype(np.float32)
    w = guidance_weights(EditSettings(guidance=1.5, root_guidance=0.0))
    assert w.shape == (84,) and (w[:ROOT_CHANNELS] == 0.0).all() and (w[ROOT_CHANNELS:] == 1.5).all()
    a = edit_keypoints(kp, text, two_rows, None, norm, EditSettings(seed=4, steps=6, guidance=1.5, root_guidance=0.0))
    b = edit_keypoints(kp, text, premixed, None, norm, EditSettings(seed=4, steps=6, guidance=0.0))
    np.testing.assert_array_equal(a, b)
    assert guidance_weights(EditSettings(guidance=2.0, root_guidance=2.0)) == 2.0      # the scalar path


def test_root_guidance_default_comes_from_the_manifest(tiny_weights_copy):
    path = tiny_weights_copy / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["sampler_defaults"]["root_guidance"] = 0.5
    path.write_text(json.dumps(manifest))
    ed = engine.Editor(tiny_weights_copy)
    assert ed.default_settings.root_guidance == 0.5 and ed.settings(root_guidance=1.0).root_guidance == 1.0


# ----------------------------------------------------------------------------- the CLI door
@pytest.mark.parametrize("extra,needle", [
    (["--guidance", "nan"], "--guidance: guidance must be a finite number, got nan"),
    (["--guidance", "inf"], "--guidance: guidance must be a finite number, got inf"),
    (["--coordinator", "nan"], "--coordinator: coordinator_strength must be a finite number"),
    (["--coordinator", "-1e9"], "--coordinator: coordinator_strength must be at least 0"),
    (["--root-guidance", "nan"], "--root-guidance: root_guidance must be a finite number"),
    (["--seed", "-3"], "--seed: seed must be at least 0"),
    (["--steps", "500"], "--steps: steps must be between 1 and 100 for these weights"),
])
def test_cli_bad_settings_exit_2_naming_the_option(walk_npz, tmp_path, tiny_weights, capsys, extra, needle):
    out = tmp_path / "o.npz"
    assert run(["edit", walk_npz, "-i", "raise the arm", "-o", out, "--weights", tiny_weights, *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_cli_negative_frames_are_frames_not_an_option(walk_npz, tmp_path, tiny_weights, capsys):
    out = tmp_path / "o.npz"
    assert run(["edit", walk_npz, "-i", "raise the arm", "-o", out, "--weights", tiny_weights,
                "--frames", "-50:-10", "-q"]) == 1
    assert "frame range -50..-10 lies outside the clip, which has frames 1..91" in capsys.readouterr().err


@pytest.mark.parametrize("key,value,needle", [
    ("guidance", "nan", "\"guidance\": guidance must be a number, got the text 'nan'"),
    ("seed", 1.5, "seeds must be whole numbers, got 1.5"),                  # batch.py expands seed lists itself
    ("coordinator", -1e9, "\"coordinator\": coordinator_strength must be at least 0"),
    ("root_guidance", float("inf"), "\"root_guidance\": root_guidance must be a finite number, got inf"),
    ("instruction", 42, "instructions must be text"),
    ("frames", "40:20", "\"frames\": frame range 40..20 is reversed"),
    ("in_place", "no", "in_place must be true or false"),
])
def test_batch_bad_values_fail_that_job_with_a_clear_message(walk_npz, tmp_path, tiny_weights, capsys, key, value,
                                                             needle):
    good = {"input": str(walk_npz), "instruction": "raise the arm", "output": "good.npz", "steps": 2}
    bad = {**good, "output": "bad.npz", key: value}
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps([bad, good]).replace("Infinity", "1e999"))
    assert run(["batch", jobs, "--weights", tiny_weights, "-q"]) == 1
    rows = capsys.readouterr().out.splitlines()
    failed = next(r for r in rows if r.startswith("1 "))
    assert "FAILED" in failed and needle in failed, rows
    assert any(r.startswith("2 ") and " ok " in r for r in rows), rows
    assert (tmp_path / "good.npz").is_file() and not (tmp_path / "bad.npz").exists()


def test_a_manifest_default_reaches_cli_batch_eval_and_bench(tiny_weights, tmp_path, walk_npz):
    """One default changed in the manifest (steps 4 -> 3) is what `edit`, `batch`, models.eval and the bench
    run with, and what their results record (the panel: tests/ui/test_blender_ui.py)."""
    from models.eval.pipeline import load_weights_networks, row_settings
    from tools.bench import run_bench

    folder = tmp_path / "weights"
    shutil.copytree(tiny_weights, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["sampler_defaults"]["steps"] = 3
    (folder / "manifest.json").write_text(json.dumps(manifest))

    out = tmp_path / "edit.usda"
    assert run(["edit", walk_npz, "-i", "raise the arm", "-o", out, "--weights", folder, "-q"]) == 0
    assert "int steps = 3" in out.read_text()
    ed = engine.get_editor(folder)
    assert ed.stats.denoiser_calls == 3 * ed.stats.windows_sampled > 0
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps([{"input": str(walk_npz), "instruction": "wave", "output": "batch.usda"}]))
    assert run(["batch", jobs, "--weights", folder, "-q"]) == 0
    assert "int steps = 3" in (tmp_path / "batch.usda").read_text()
    nets = load_weights_networks(folder, "full", threads=1)
    assert nets.settings.steps == 3 and row_settings(nets, coordinator_strength=0.0).steps == 3
    summary = run_bench(seconds=2.0, weights=folder, reference=False)["summary"]
    assert summary["settings"]["steps"] == 3 and summary["denoiser_calls"] == 3 * summary["windows"]
