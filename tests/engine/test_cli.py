"""The CLI (motionrefit_addon/cli.py) through run(argv) in-process and `python -m motionrefit_addon`
subprocesses: argument errors, .npz/.bvh/.usda outputs, atomic writes, batch isolation."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.core.fk import joint_positions
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.bvh import write_bvh
from motionrefit_addon.io.npz import read_npz, write_npz

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A 4 s walk as .npz and as a BVH on the SMPL-X tree; a 1 s walk that is too short."""
    d = tmp_path_factory.mktemp("cli-inputs")
    walk = walk_clip(4.0, 30.0)
    write_npz(walk, d / "walk.npz")
    write_bvh(walk, d / "walk.bvh")
    write_npz(walk_clip(1.0, 30.0), d / "short.npz")
    return d


def _pm(*args, cwd=REPO, timeout=300):
    """``python -m motionrefit_addon ARGS`` in a subprocess; returns the CompletedProcess."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "motionrefit_addon", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


# ------------------------------------------------------------------------------- arguments
def test_help_and_usage_codes(capsys):
    assert run(["--help"]) == 0
    assert "edit" in capsys.readouterr().out
    for sub in ("edit", "batch", "export-usd", "import-bvh", "demo"):
        assert run([sub, "--help"]) == 0
    assert run([]) == 2
    assert run(["frobnicate"]) == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["edit", "{d}/walk.npz", "-o", "{d}/o.npz"], "--instruction"),
    (["edit", "{d}/walk.npz", "-i", "raise the arm"], "-o OUTPUT"),
    (["edit", "{d}/walk.txt", "-i", "raise the arm", "-o", "{d}/o.npz"], "unsupported type"),
    (["edit", "{d}/walk.npz", "-i", "raise the arm", "-o", "{d}/o.fbx"], "unsupported type"),
    (["edit", "{d}/walk.npz", "-i", "raise the arm", "-o", "{d}/walk.npz"], "--in-place"),
    (["edit", "{d}/walk.npz", "-i", "raise the arm", "--in-place"], "only works for .blend"),
    (["edit", "{d}/walk.npz", "-i", "   ", "-o", "{d}/o.npz"], "instruction is empty"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--frames", "5"], "FIRST:LAST"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--frames", "a:b"], "whole frame numbers"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--frames", "50:10"], "reversed"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--steps", "0"], "at least 1"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--object", "Rig"], ".blend inputs"),
    (["edit", "{d}/walk.npz", "-i", "raise", "-o", "{d}/o.npz", "--seed", "x"], "invalid int"),
])
def test_argument_errors_exit_2(inputs, capsys, argv, needle):
    argv = [a.format(d=inputs) for a in argv]
    assert run(argv) == 2
    assert needle in capsys.readouterr().err
    assert not (inputs / "o.npz").exists()


# ---------------------------------------------------------------------------------- edits
def test_edit_npz_to_npz_in_process(inputs, tmp_path, tiny_weights, capsys):
    out = tmp_path / "edited.npz"
    rc = run(["edit", inputs / "walk.npz", "-i", "raise the left arm higher", "-o", out, "--weights", tiny_weights,
              "--seed", "2", "--steps", "3", "-q"])
    assert rc == 0, capsys.readouterr().err
    assert f"wrote {out}" in capsys.readouterr().out
    src, edited = read_npz(inputs / "walk.npz"), read_npz(out)
    assert edited.num_frames == src.num_frames and edited.fps == src.fps
    assert not np.allclose(joint_positions(edited), joint_positions(src))
    assert [p.name for p in tmp_path.iterdir()] == ["edited.npz"]           # no temp files left


def test_edit_temporal_via_cli_keeps_outside(inputs, tmp_path, tiny_weights):
    out = tmp_path / "part.npz"
    assert run(["edit", inputs / "walk.npz", "-i", "raise the left arm", "-o", out, "--frames", "40:80",
                "--weights", tiny_weights, "-q"]) == 0
    src, edited = read_npz(inputs / "walk.npz"), read_npz(out)
    ps, pe = joint_positions(src), joint_positions(edited)
    # .npz frames are numbered from 1: frames 40..80 are indices 39..79
    np.testing.assert_allclose(pe[:39], ps[:39], atol=1e-9)
    np.testing.assert_allclose(pe[80:], ps[80:], atol=1e-9)
    assert np.abs(pe[39:80] - ps[39:80]).max() > 1e-3
    assert np.abs(pe[50:70] - ps[50:70]).max() > 1e-3


def test_keep_root_path_flag_and_batch_key(inputs, tmp_path, tiny_weights):
    """``--keep-root-path`` (and the batch key) keeps the pelvis on the source's ground path."""
    src = read_npz(inputs / "walk.npz")
    pelvis = lambda c: joint_positions(c)[:, 0][:, [0, 2]]   # noqa: E731  (Y-up model space)
    out = tmp_path / "held.npz"
    assert run(["edit", inputs / "walk.npz", "-i", "raise the left arm", "-o", out, "--weights", tiny_weights,
                "--keep-root-path", "--no-clean-feet", "-q"]) == 0
    assert np.abs(pelvis(read_npz(out)) - pelvis(src)).max() < 0.01
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps([{"input": str(inputs / "walk.npz"), "instruction": "raise the left arm",
                                 "output": "b.npz", "keep_root_path": True, "clean_feet": False}]))
    assert run(["batch", jobs, "--weights", tiny_weights, "-q"]) == 0
    assert np.abs(pelvis(read_npz(tmp_path / "b.npz")) - pelvis(src)).max() < 0.01


@pytest.mark.parametrize("suffix", [".bvh", ".usda"])
def test_edit_bvh_input(inputs, tmp_path, tiny_weights, suffix):
    out = tmp_path / f"edited{suffix}"
    assert run(["edit", inputs / "walk.bvh", "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "-q"]) == 0
    assert out.stat().st_size > 1000
    if suffix == ".bvh":
        from motionrefit_addon.io.bvh import bvh_to_clip, read_bvh
        back = bvh_to_clip(read_bvh(out))
        assert back.num_frames == 121 and back.fps == pytest.approx(30.0)
    else:
        from pxr import Usd, UsdSkel
        stage = Usd.Stage.Open(str(out))
        anims = [p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
        assert len(anims) == 1 and stage.GetTimeCodesPerSecond() == 30.0


def test_edit_failures_exit_1_and_leave_outputs_alone(inputs, tmp_path, tiny_weights, capsys):
    out = tmp_path / "keep.npz"
    out.write_bytes(b"previous result")
    assert run(["edit", inputs / "short.npz", "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "-q"]) == 1
    err = capsys.readouterr().err
    assert "too short" in err and "1.5 s" in err
    assert run(["edit", inputs / "missing.npz", "-i", "raise", "-o", out, "--weights", tiny_weights]) == 1
    assert "no such file" in capsys.readouterr().err
    assert run(["edit", inputs / "walk.npz", "-i", "raise", "-o", out, "--weights", tmp_path / "nowhere"]) == 1
    assert "manifest.json is missing" in capsys.readouterr().err
    assert run(["edit", inputs / "walk.npz", "-i", "raise", "-o", out, "--frames", "300:400",
                "--weights", tiny_weights]) == 1
    assert "outside the clip" in capsys.readouterr().err
    assert out.read_bytes() == b"previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.npz"]


def test_python_m_door(inputs, tmp_path, tiny_weights):
    out = tmp_path / "door.npz"
    done = _pm("edit", inputs / "walk.npz", "--instruction", "raise the left arm higher", "-o", out,
               "--weights", tiny_weights, "--steps", "2")
    assert done.returncode == 0, done.stderr
    assert out.is_file() and "denoising" in done.stderr
    bad = _pm("edit", inputs / "walk.npz", "--instruction", " ", "-o", out)
    assert bad.returncode == 2 and "instruction is empty" in bad.stderr
    short = _pm("edit", inputs / "short.npz", "-i", "raise", "-o", tmp_path / "x.npz", "--weights", tiny_weights)
    assert short.returncode == 1 and "too short" in short.stderr and not (tmp_path / "x.npz").exists()
    assert _pm("--help").returncode == 0


# ---------------------------------------------------------------------------------- batch
def test_batch_isolates_failures(inputs, tmp_path, tiny_weights, capsys):
    jobs = {
        "defaults": {"steps": 2},
        "jobs": [
            {"input": str(inputs / "walk.npz"), "instruction": "raise the left arm", "output": "out/a.npz"},
            {"input": str(inputs / "missing.npz"), "instruction": "raise the left arm", "output": "out/b.npz"},
            {"input": str(inputs / "walk.bvh"), "instruction": "kick", "output": "out/c.usda", "seed": 5},
            {"input": str(inputs / "walk.npz"), "instruction": "wave", "output": "out/d.npz", "colour": "red"},
            {"input": str(inputs / "short.npz"), "instruction": "wave", "output": "out/e.npz"},
            {"input": str(inputs / "walk.npz"), "instruction": "wave", "output": "out/f.npz", "frames": [20, 60]},
            "not a job",
        ],
    }
    path = tmp_path / "jobs.json"
    path.write_text(json.dumps(jobs))
    rc = run(["batch", path, "--weights", tiny_weights, "-q"])
    out = capsys.readouterr().out
    assert rc == 1
    assert (tmp_path / "out" / "a.npz").is_file() and (tmp_path / "out" / "c.usda").is_file()
    assert (tmp_path / "out" / "f.npz").is_file()
    assert not any((tmp_path / "out" / n).exists() for n in ("b.npz", "d.npz", "e.npz"))
    lines = [l for l in out.splitlines() if l[:1].isdigit() and "succeeded" not in l]
    assert [("ok" if "  ok  " in l else "FAILED") for l in lines] == ["ok", "FAILED", "ok", "FAILED", "FAILED", "ok", "FAILED"]
    assert "no such file" in lines[1] and "unknown key(s) colour" in lines[3] and "too short" in lines[4]
    assert "3 of 7 job(s) succeeded" in out


def test_batch_all_ok_and_bad_json(inputs, tmp_path, tiny_weights, capsys):
    path = tmp_path / "jobs.json"
    path.write_text(json.dumps([{"input": str(inputs / "walk.npz"), "instruction": "raise", "output": "a.npz",
                                 "steps": 1}]))
    assert run(["batch", path, "--weights", tiny_weights, "-q"]) == 0
    (tmp_path / "broken.json").write_text("[{")
    assert run(["batch", tmp_path / "broken.json"]) == 1
    assert "not a readable JSON" in capsys.readouterr().err
    (tmp_path / "obj.json").write_text('{"jobs": 3}')
    assert run(["batch", tmp_path / "obj.json"]) == 1
