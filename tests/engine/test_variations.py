"""Variations: N candidates in one batched run (core/sampler.edit_keypoints_batch, Editor.edit_variations),
each equal to the single edit with its seed; the CLI's --variations and the batch key ``variations``."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.core import engine
from motionrefit_addon.core.errors import SettingsError
from motionrefit_addon.core.fk import keypoints
from motionrefit_addon.core.normalize import Normalizer
from motionrefit_addon.core.sampler import edit_keypoints, edit_keypoints_batch
from motionrefit_addon.core.schedulers import DDPMScheduler
from motionrefit_addon.core.settings import MAX_SEED, MAX_VARIATIONS, EditSettings, check_variations
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.npz import read_npz, write_npz

KEYPOINT_TOL_M = 1e-5


@pytest.fixture(scope="module")
def editor(tiny_weights):
    return engine.get_editor(tiny_weights)


def _assert_same_edit(a, b):
    np.testing.assert_allclose(keypoints(a), keypoints(b), atol=KEYPOINT_TOL_M, rtol=0)
    np.testing.assert_allclose(a.root_positions, b.root_positions, atol=KEYPOINT_TOL_M, rtol=0)


# ------------------------------------------------------------------------------------ the engine
@pytest.mark.parametrize("case", ["whole clip", "range with coordinator"])
def test_each_variation_is_the_single_edit_with_its_seed(editor, walk6, case):
    overrides = dict(seed=11) if case == "whole clip" else dict(seed=3, frames=(40, 120), coordinator_strength=1.0)
    settings = editor.settings(**overrides)
    runs = editor.edit_variations(walk6, "raise the left arm higher", settings, 4)
    batched_calls = editor.stats.denoiser_calls
    assert editor.stats.candidates == 4 and editor.stats.as_dict()["candidates"] == 4
    assert len(runs) == 4
    for i, result in enumerate(runs):
        assert result.meta["settings"] == settings.variation(i).as_dict()
        assert result.meta["settings"]["seed"] == settings.seed + i
        assert result.meta["variation"] == i + 1 and result.meta["variations"] == 4
        single = editor.edit(walk6, "raise the left arm higher", EditSettings.from_dict(result.meta["settings"]))
        _assert_same_edit(result, single)
        assert "variation" not in single.meta
    # one batched network call per step and window for all four (what one edit makes)
    assert batched_calls == editor.stats.denoiser_calls
    # the candidates differ from one another
    for i in range(1, 4):
        assert np.abs(keypoints(runs[0]) - keypoints(runs[i])).max() > 1e-3
    if settings.frames is not None:          # outside the range: the source's keys, in every variation
        for result in runs:
            np.testing.assert_array_equal(result.rotations[:39], walk6.rotations[:39])


def test_variations_are_deterministic_and_one_is_plain_edit(editor, walk6):
    settings = editor.settings(seed=2)
    a = editor.edit_variations(walk6, "wave", settings, 3)
    b = editor.edit_variations(walk6, "wave", settings, 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.rotations, y.rotations)
        np.testing.assert_array_equal(x.root_positions, y.root_positions)
    (one,) = editor.edit_variations(walk6, "wave", settings, 1)
    plain = editor.edit(walk6, "wave", settings)
    np.testing.assert_array_equal(one.rotations, plain.rotations)      # N=1 is the edit itself, bit for bit
    np.testing.assert_array_equal(one.rotations, a[0].rotations)


def test_progress_spans_the_whole_batch_and_cancel_stops_it(editor, walk6):
    seen = []
    editor.edit_variations(walk6, "wave", editor.settings(seed=0), 3, progress=lambda f, s: seen.append((f, s)))
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    steps = [f for f, s in seen if s == "denoising"]
    assert len(steps) == editor.stats.denoiser_calls and steps[-1] == pytest.approx(0.9)
    assert [s for _, s in seen if s.startswith("fitting")] == ["fitting 1/3", "fitting 2/3", "fitting 3/3"]

    calls = {"n": 0}

    def cancel_later():
        calls["n"] += 1
        return calls["n"] > 3
    with pytest.raises(engine.Cancelled):
        editor.edit_variations(walk6, "wave", editor.settings(seed=0), 4, cancel=cancel_later)
    event = threading.Event()
    event.set()
    with pytest.raises(engine.Cancelled):
        engine.edit_variations(walk6, "wave", None, 2, weights=editor, cancel=event)


@pytest.mark.parametrize("count, needle", [(0, "at least 1"), (MAX_VARIATIONS + 1, "at most 8"), (2.5, "whole number"),
                                           (True, "whole number"), ("4", "whole number")])
def test_variation_count_is_checked(editor, walk6, count, needle):
    with pytest.raises(SettingsError, match=needle) as info:
        editor.edit_variations(walk6, "wave", None, count)
    assert info.value.name == "variations"


def test_seeds_must_not_run_past_the_largest(editor, walk6):
    assert check_variations(8.0) == 8
    assert EditSettings(seed=MAX_SEED - 1).variation(1).seed == MAX_SEED
    with pytest.raises(SettingsError, match="smaller seed"):
        editor.edit_variations(walk6, "wave", editor.settings(seed=MAX_SEED), 2)


# ------------------------------------------------------------------------------------ the sampler
def _numpy_denoiser(seed=0):
    """A row-wise numpy "x0" denoiser (random weights): each output row depends only on its own inputs."""
    rng = np.random.default_rng(seed)
    a, c, v = rng.normal(scale=0.1, size=(84, 84)), rng.normal(scale=0.5, size=(384, 84)), rng.normal(size=84)
    seen = []

    def fn(x_t, original, t, text, progress):
        seen.append(x_t.shape[0])
        h = x_t @ a + (text @ c)[:, None] + (t / 100.0)[:, None, None] * v + progress[:, None, None]
        return (original + 0.05 * np.tanh(h)).astype(np.float32)
    return fn, seen


def test_sampler_batch_matches_single_runs_with_a_stochastic_scheduler_and_a_row_wrapper():
    """DDPM draws noise at every step: each candidate must draw from its own generator. A wrapper that holds
    channels to the source row by row (like the body-part lock) composes with the batch."""
    from motionrefit_addon.core.diffusion import NoiseSchedule
    rng = np.random.default_rng(5)
    motion = np.cumsum(rng.normal(scale=0.01, size=(30, 28, 3)), axis=0) + rng.normal(scale=0.3, size=(1, 28, 3))
    norm = Normalizer((-1.0, -0.5, -1.0), (1.0, 2.0, 1.0))
    text = rng.normal(size=384).astype(np.float32)
    den, seen = _numpy_denoiser()

    def hold(x_t, original, t, text, progress):          # channels 9..17 held to the source, per row
        out = den(x_t, original, t, text, progress)
        out[..., 9:18] = original[..., 9:18]
        return out

    scheduler = DDPMScheduler(NoiseSchedule(num_steps=20))
    settings = EditSettings(seed=40, steps=20, guidance=1.5)
    batch = edit_keypoints_batch(motion, text, hold, None, norm, settings, 3, scheduler=scheduler)
    assert batch.shape == (3,) + motion.shape and set(seen) == {6}
    for i in range(3):
        single = edit_keypoints(motion, text, hold, None, norm, settings.variation(i), scheduler=scheduler)
        np.testing.assert_allclose(batch[i], single, atol=1e-9, rtol=0)
    assert np.abs(batch[0] - batch[1]).max() > 1e-3


def test_sampler_rejects_a_denoiser_that_drops_the_batch():
    motion = np.zeros((16, 28, 3)) + np.linspace(0, 1, 28)[None, :, None]
    norm = Normalizer((-1.0, -0.5, -1.0), (1.0, 2.0, 1.0))
    with pytest.raises(ValueError, match="must keep the batch"):
        edit_keypoints_batch(motion, np.zeros(384, np.float32), lambda x, o, t, e, p: x[:2], None, norm,
                             EditSettings(steps=2), 3)


# ------------------------------------------------------------------------------------ CLI and batch
def test_cli_variations_write_one_file_each(tmp_path, tiny_weights, capsys):
    src = tmp_path / "walk.npz"
    write_npz(walk_clip(4.0, 30.0), src)
    assert run(["edit", str(src), "-i", "wave", "-o", str(tmp_path / "out.npz"), "--seed", "7", "--variations", "3",
                "--steps", "2", "--weights", str(tiny_weights), "-q"]) == 0
    out = capsys.readouterr().out
    assert "3 variations, seeds 7..9" in out
    files = [tmp_path / f"out_v{k}.npz" for k in (1, 2, 3)]
    assert all(f.is_file() for f in files) and not (tmp_path / "out.npz").exists()
    assert run(["edit", str(src), "-i", "wave", "-o", str(tmp_path / "single.npz"), "--seed", "8", "--steps", "2",
                "--weights", str(tiny_weights), "-q"]) == 0
    np.testing.assert_allclose(keypoints(read_npz(files[1])), keypoints(read_npz(tmp_path / "single.npz")),
                               atol=KEYPOINT_TOL_M, rtol=0)
    for bad, needle in (("0", "at least 1"), ("9", "at most 8")):
        assert run(["edit", str(src), "-i", "wave", "-o", str(tmp_path / "x.npz"), "--variations", bad,
                    "--weights", str(tiny_weights)]) == 2
        assert needle in capsys.readouterr().err


def test_batch_key_variations(tmp_path, tiny_weights, capsys):
    src = tmp_path / "walk.npz"
    write_npz(walk_clip(4.0, 30.0), src)
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps({"defaults": {"steps": 2}, "jobs": [
        {"input": "walk.npz", "instruction": "wave", "output": "out/{stem}_{seed}.npz", "seed": [0, 10],
         "variations": 2},
        {"input": "walk.npz", "instruction": "kick", "output": "bad.npz", "variations": 12}]}))
    assert run(["batch", str(jobs), "--workers", "1", "--weights", str(tiny_weights), "-q"]) == 1
    out = capsys.readouterr().out
    assert "variations must be at most 8" in out and "2 of 3 job(s) succeeded" in out
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["walk_0_v1.npz", "walk_0_v2.npz", "walk_10_v1.npz", "walk_10_v2.npz"]
    # seeds 10, 11 of the second job are its own: not the first job's 0, 1
    assert not np.allclose(keypoints(read_npz(tmp_path / "out" / "walk_0_v2.npz")),
                           keypoints(read_npz(tmp_path / "out" / "walk_10_v2.npz")), atol=1e-3)
    # --skip-existing skips a job only when every variation's file is there
    (tmp_path / "out" / "walk_10_v2.npz").unlink()
    jobs.write_text(json.dumps({"defaults": {"steps": 2}, "jobs": [
        {"input": "walk.npz", "instruction": "wave", "output": "out/{stem}_{seed}.npz", "seed": [0, 10],
         "variations": 2}]}))
    assert run(["batch", str(jobs), "--workers", "1", "--weights", str(tiny_weights), "-q", "--skip-existing"]) == 0
    out = capsys.readouterr().out
    assert "1 skipped" in out and (tmp_path / "out" / "walk_10_v2.npz").is_file()
