"""Issue 16: hostile input files get a clear error (the file, the place, the fix) and the
documented exit code -- 1 for a file that cannot be used or a failed job, 2 for bad arguments,
130 for an interrupt -- never a traceback or an "unexpected" error. Plus the batch output-path
rule and the clean-up of temporary files that killed saves leave behind."""
from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.bvh import BvhError, parse_bvh, write_bvh
from motionrefit_addon.io.npz import write_npz

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def walk_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    walk = walk_clip(4.0, 30.0)
    write_bvh(walk, d / "walk.bvh")
    write_npz(walk, d / "walk.npz")
    with np.load(d / "walk.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return {"dir": d, "bvh": (d / "walk.bvh").read_text(), "npz": arrays}


def _edit(path, out, weights, capsys):
    rc = run(["edit", path, "-i", "raise the left arm", "-o", out, "--weights", weights, "-q"])
    err = capsys.readouterr().err
    # the CLI's catch-all says "unexpected SomeError: ..." (a bug); a parser's own words ("unexpected EOF") may appear
    assert "Traceback" not in err and not re.search(r"unexpected [A-Z]\w*(Error|Exception)\b", err), err
    return rc, err


def _replace_line(text, startswith, new):
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.strip().startswith(startswith))
    lines[i] = new
    return "\n".join(lines) + "\n", i + 1


# ------------------------------------------------------------------------------------- BVH
@pytest.mark.parametrize("case, needles", [
    ("nan_offset", ["OFFSET has a non-finite value", "re-export"]),
    ("inf_offset", ["OFFSET has a non-finite value"]),
    ("root_1e308", ["pelvis.Xposition", "out of range", "units"]),
    ("frame_time_tiny", ["Frame Time", "1 to 1000 fps"]),
    ("frame_time_huge", ["Frame Time", "1 to 1000 fps"]),
    ("frames_0", ["'Frames: 0'", "at least 1 frame"]),
    ("deep_1500", ["more than 1000 joints"]),
])
def test_bad_bvh_values_are_clear_errors(walk_files, tmp_path, tiny_weights, capsys, case, needles):
    text = walk_files["bvh"]
    line = None
    if case in ("nan_offset", "inf_offset"):
        text, line = _replace_line(text, "OFFSET", "  OFFSET 0 nan 0" if case == "nan_offset" else "OFFSET inf 0 0")
    elif case == "root_1e308":
        lines = text.splitlines()
        first = lines.index("MOTION") + 3
        vals = lines[first + 5].split()
        vals[0] = "1e308"
        lines[first + 5] = " ".join(vals)
        text, line = "\n".join(lines) + "\n", first + 6
    elif case.startswith("frame_time"):
        text, line = _replace_line(text, "Frame Time:", "Frame Time: " + ("1e-320" if case == "frame_time_tiny" else "1e300"))
    elif case == "frames_0":
        lines = text.splitlines()
        m = lines.index("MOTION")
        text = "\n".join(lines[:m + 1] + ["Frames: 0", lines[m + 2]]) + "\n"
    elif case == "deep_1500":
        text = _chain(1500)
    path = tmp_path / f"{case}.bvh"
    path.write_text(text)
    out = tmp_path / "out.npz"
    rc, err = _edit(path, out, tiny_weights, capsys)
    assert rc == 1 and not out.exists()
    assert err.startswith("error: ") and f"{case}.bvh" in err
    for needle in needles:
        assert needle in err, err
    if line is not None:
        assert f"line {line}:" in err, err
    assert "weights" not in err    # the problem is the file, not the weights


def _chain(depth: int, root: str = "pelvis") -> str:
    lines = ["HIERARCHY"]
    for d in range(depth):
        lines += [("ROOT " if d == 0 else "JOINT ") + (root if d == 0 else f"j{d}"), "{", "OFFSET 0 1 0",
                  "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if d == 0 else "CHANNELS 0"]
    lines += ["}"] * depth + ["MOTION", "Frames: 2", "Frame Time: 0.0333333", "0 0 0 0 0 0", "1 0 0 0 0 0"]
    return "\n".join(lines) + "\n"


def test_deep_hierarchy_parses_without_recursion():
    motion = parse_bvh(_chain(999))      # main's recursive parser raised RecursionError from ~997 joints
    assert motion.num_joints == 999 and motion.parents[-1] == 997
    pos, _ = motion.forward_kinematics()
    assert np.allclose(pos[1, -1], [1, 998, 0])
    with pytest.raises(BvhError, match="more than 1000 joints"):
        parse_bvh(_chain(1001))


def test_unknown_skeleton_says_what_is_wrong_and_how_to_fix(tmp_path, tiny_weights, capsys):
    path = tmp_path / "robot.bvh"
    path.write_text(_chain(3, root="Base"))
    rc, err = _edit(path, tmp_path / "o.npz", tiny_weights, capsys)
    assert rc == 1
    assert "robot.bvh" in err and "3 joints: Base, j1, j2" in err and "no 'pelvis' joint" in err
    assert "no Hips" in err and "retarget it onto an SMPL-X armature" in err
    assert "file name" not in err and "dataset-N" not in err


def test_renamed_bandai_take_loads(bandai_bvh, tmp_path, tiny_weights, capsys):
    """A real Bandai capture saved as walk.bvh: no labels needed from the file name any more."""
    src = next(p for p in bandai_bvh if "_walk_" in p.name)
    renamed = tmp_path / "walk.bvh"
    renamed.write_bytes(src.read_bytes())
    out = tmp_path / "walk_edit.npz"
    rc = run(["edit", renamed, "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "-q", "--steps", "1",
              "--frames", "1:60"])
    assert rc == 0, capsys.readouterr().err
    assert out.is_file()


# ------------------------------------------------------------------------------------- npz
def _npz_bytes(arrays, compressed=False):
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def _bomb(arrays):
    """poses.npy declares 10**10 frames."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in arrays.items():
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(v))
            raw = data.getvalue()
            if k == "poses":
                h = io.BytesIO()
                np.lib.format.write_array_header_1_0(h, {"descr": "<f8", "fortran_order": False,
                                                         "shape": (10 ** 10, 165)})
                raw = h.getvalue() + raw[-800:]
            zf.writestr(f"{k}.npy", raw)
    return buf.getvalue()


def _corrupt_deflate(arrays):
    raw = bytearray(_npz_bytes(arrays, compressed=True))
    with zipfile.ZipFile(io.BytesIO(bytes(raw))) as zf:
        info = zf.getinfo("poses.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for k in range(start + 20, start + 60):
        raw[k] ^= 0x5A
    return bytes(raw)


@pytest.mark.parametrize("case, needles", [
    ("truncated", ["cannot read as .npz", "zip archive"]),
    ("empty", ["cannot read as .npz"]),
    ("deflate", ["'poses' cannot be read", "damaged or truncated"]),
    ("rate_list", ["'mocap_frame_rate' must be one number", "(2,)"]),
    ("rate_inf", ["'mocap_frame_rate' must be 1 to 1000 frames per second", "inf"]),
    ("bomb", ["'poses' declares shape (10000000000, 165)", "1,000,000 frames"]),
    ("complex", ["'poses' holds complex numbers", "real part"]),
    ("pickle", ["Python objects (a pickle)", "never loads"]),
    ("nan_trans", ["'trans' has a non-finite value in frame 3"]),
    ("npy", ["single .npy array", "numpy.savez"]),
    ("header_syntax", ["'poses' cannot be read (TokenError", "damaged or truncated"]),   # found by the long fuzz run
])
def test_bad_npz_files_are_clear_errors(walk_files, tmp_path, tiny_weights, capsys, case, needles):
    a = dict(walk_files["npz"])
    if case == "truncated":
        data = _npz_bytes(a)[:5000]
    elif case == "empty":
        data = b""
    elif case == "deflate":
        data = _corrupt_deflate(a)
    elif case == "rate_list":
        data = _npz_bytes({**a, "mocap_frame_rate": np.array([30, 60])})
    elif case == "rate_inf":
        data = _npz_bytes({**a, "mocap_frame_rate": np.float64(np.inf)})
    elif case == "bomb":
        data = _bomb(a)
    elif case == "complex":
        data = _npz_bytes({**a, "poses": a["poses"] + 0.5j})
    elif case == "pickle":
        data = _npz_bytes({**a, "trans": np.array([{"frame": 1}], dtype=object)})
    elif case == "nan_trans":
        trans = a["trans"].copy()
        trans[3, 1] = np.nan
        data = _npz_bytes({**a, "trans": trans})
    elif case == "header_syntax":   # an unclosed '(' in poses.npy's header dict
        raw = bytearray(_npz_bytes(a))
        at = raw.index(b"'shape': (")
        close = raw.index(b")", at)
        raw[close:close + 1] = b" "
        data = bytes(raw)
    else:
        buf = io.BytesIO()
        np.save(buf, a["poses"])
        data = buf.getvalue()
    path = tmp_path / f"{case}.npz"
    path.write_bytes(data)
    out = tmp_path / "out.npz"
    rc, err = _edit(path, out, tiny_weights, capsys)
    assert rc == 1 and not out.exists()
    assert f"{case}.npz" in err
    for needle in needles:
        assert needle in err, err


# ----------------------------------------------------------------------- jobs JSON, manifest
def test_hostile_job_files(walk_files, tmp_path, tiny_weights, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    assert run(["batch", deep, "--weights", tiny_weights, "-q"]) == 1
    err = capsys.readouterr().err
    assert "nested too deeply" in err and "Traceback" not in err
    empty = tmp_path / "empty.json"    # found by the jobs fuzz: "0 of 0 job(s) succeeded", exit 0
    empty.write_text('{"jobs": []}')
    assert run(["batch", empty, "--weights", tiny_weights, "-q"]) == 1
    assert "the job list is empty" in capsys.readouterr().err
    bom = tmp_path / "bom.json"        # Windows editors write a byte-order mark
    bom.write_text(json.dumps([{"input": str(walk_files["dir"] / "walk.npz"), "instruction": "raise",
                                "output": "b.npz", "steps": 1}]), encoding="utf-8-sig")
    assert run(["batch", bom, "--weights", tiny_weights, "-q"]) == 0
    assert (tmp_path / "b.npz").is_file()


@pytest.mark.parametrize("change, needle", [
    ({"bytes": "lots"}, "files.denoiser.bytes must be the file size as a whole number of bytes, got \"lots\""),
    ({"bytes": -3}, "files.denoiser.bytes must be"),
    ({"bytes": 1.5}, "files.denoiser.bytes must be"),
    ({"sha256": 12}, "files.denoiser.sha256 must be 64 hexadecimal digits"),
    ({"path": None}, "files.denoiser.path must be a file name"),
    ({"path": "x" * 10_000}, "is unreadable: File name too long"),     # found by the long fuzz run
])
def test_hostile_manifest_entries(walk_files, tmp_path, tiny_weights_copy, capsys, change, needle):
    mpath = tiny_weights_copy / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["files"]["denoiser"].update(change)
    mpath.write_text(json.dumps(manifest))
    rc, err = _edit(walk_files["dir"] / "walk.npz", tmp_path / "o.npz", tiny_weights_copy, capsys)
    assert rc == 1 and needle in err, err
    assert "manifest.json is an invalid manifest" in err or "File name too long" in err


def test_hostile_manifest_structure(tiny_weights_copy):
    from motionrefit_addon.core.weights import WeightsError, load_manifest
    mpath = tiny_weights_copy / "manifest.json"
    good = json.loads(mpath.read_text())
    for change, needle in (({"sampler_defaults": [1, 2]}, "'sampler_defaults' must be an object"),
                           ({"format_version": True}, "format_version is True"),
                           ({"export": "x"}, "'export' must be an object")):
        mpath.write_text(json.dumps({**good, **change}))
        with pytest.raises(WeightsError, match=needle):
            load_manifest(tiny_weights_copy)
    mpath.write_text(json.dumps({**good, "constants": {**good["constants"], "window": -16}}))
    with pytest.raises(WeightsError, match="constants.window must be a positive number"):
        load_manifest(tiny_weights_copy)
    mpath.write_text("{" * 50_000)
    with pytest.raises(WeightsError, match="is unreadable"):
        load_manifest(tiny_weights_copy)


# ------------------------------------------------------------------------------ batch paths
def test_batch_output_path_rule(walk_files, tmp_path, tiny_weights, capsys):
    """Relative outputs are relative to the job file's folder; '..' and absolute paths are honoured as
    written; an existing output is replaced atomically and the result line says so."""
    jobs_dir = tmp_path / "shots" / "batch"
    jobs_dir.mkdir(parents=True)
    absolute = tmp_path / "elsewhere" / "abs.npz"
    existing = jobs_dir / "again.npz"
    existing.write_bytes(b"old result")
    src = str(walk_files["dir"] / "walk.npz")
    jobs = [{"input": src, "instruction": "raise", "output": "rel/a.npz"},
            {"input": src, "instruction": "raise", "output": "../../up.npz"},
            {"input": src, "instruction": "raise", "output": str(absolute)},
            {"input": src, "instruction": "raise", "output": "again.npz"}]
    (jobs_dir / "jobs.json").write_text(json.dumps({"defaults": {"steps": 1}, "jobs": jobs}))
    assert run(["batch", jobs_dir / "jobs.json", "--weights", tiny_weights, "-q"]) == 0
    out = capsys.readouterr().out
    assert (jobs_dir / "rel" / "a.npz").is_file() and (tmp_path / "up.npz").is_file() and absolute.is_file()
    assert existing.read_bytes()[:2] == b"PK"                       # replaced by the new result
    lines = [line for line in out.splitlines() if line[:1].isdigit() and "succeeded" not in line]
    assert ["replaced the file that was there" in line for line in lines] == [False, False, False, True]
    assert not [p for p in tmp_path.rglob(".*tmp*")]


# ----------------------------------------------------------------------------- interrupts
def _default_sigint():
    # a test run started in the background of a shell without job control inherits SIGINT ignored, and Python
    # keeps an ignored SIGINT ignored: give the child Ctrl+C's default, as a terminal would
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _pm(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "motionrefit_addon", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint, **kw)


def _wait_for(proc, needle, timeout=120):
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        if needle in line:
            return "".join(seen)
    raise AssertionError(f"never saw {needle!r}: {''.join(seen)}")


def test_sigint_mid_edit_exits_130_and_leaves_nothing(tmp_path, tiny_weights):
    long_walk = tmp_path / "long.npz"
    write_npz(walk_clip(300.0, 30.0), long_walk)     # long enough that the signal lands mid-edit on a fast machine
    out = tmp_path / "out" / "edited.npz"
    out.parent.mkdir()
    proc = _pm("edit", long_walk, "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "--steps", "100")
    _wait_for(proc, "denoising")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(out.parent.iterdir()) == []
