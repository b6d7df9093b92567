"""Issue 16, .blend side (real bpy, Blender 4.2 and 5.0): a truncated, garbage or damaged .blend is a
clear error (exit 1, no traceback), and the temporary file a killed save leaves is removed by the next
run that writes into the same folder."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.npz import write_npz

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def good_blend(tmp_path_factory):
    from motionrefit_addon.blender import blend_io
    d = tmp_path_factory.mktemp("blend-src")
    blend_io.build_rig_file(walk_clip(2.0, 30.0), "Walk")
    return blend_io.save_blend_atomic(d / "shot.blend")


def _huge_first_block(data: bytes) -> bytes:
    """The first file block's length field set to ~1 TB (Blender 5.0: 64-bit at byte 33; older: 32-bit at 16)."""
    raw = bytearray(data)
    if raw[7:12] == b"17-01":
        raw[33:41] = (1 << 40).to_bytes(8, "little")
    else:
        raw[16:20] = (2 ** 31 - 1).to_bytes(4, "little")
    return bytes(raw)


@pytest.mark.parametrize("case, needle", [
    ("truncated", "truncated or damaged"),
    ("header_only", "truncated or damaged"),
    ("block_length", "says it holds"),     # Blender's own message: "Missing DNA block"
    ("garbage", "not a .blend file"),
    ("empty", "not a .blend file"),
])
def test_damaged_blend_is_a_clear_error(good_blend, tmp_path, tiny_weights, capsys, case, needle):
    data = good_blend.read_bytes()
    data = {"truncated": data[: len(data) // 2], "header_only": data[:12], "block_length": _huge_first_block(data),
            "garbage": b"GARBAGE!" + os.urandom(4096) + data[12:], "empty": b""}[case]
    bad = tmp_path / f"{case}.blend"
    bad.write_bytes(data)
    out = tmp_path / "o.npz"
    rc = run(["edit", bad, "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert needle in err and f"{case}.blend" in err, err
    assert "Traceback" not in err and "unexpected" not in err
    assert bad.read_bytes() == data


_KILLED_SAVE = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, sys.argv[2])
    from motionrefit_addon.blender import blend_io
    from motionrefit_addon.demo import walk_clip
    blend_io.build_rig_file(walk_clip(2.0, 30.0), "Walk")
    def stall(src, dst):           # the save wrote its temporary file: be killed right here
        print("TEMP", src, flush=True)
        time.sleep(600)
    os.replace = stall
    blend_io.save_blend_atomic(sys.argv[1])
""")


def test_next_run_removes_what_a_killed_save_left(tmp_path, tiny_weights, capsys):
    folder = tmp_path / "shots"
    folder.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SAVE, str(folder / "edited.blend"), str(REPO)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        line = ""
        while not line.startswith("TEMP"):
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "the saving process ended before writing its temporary file"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(60)
    stale = Path(line.split(None, 1)[1].strip())
    assert stale.parent == folder and stale.is_file() and stale.stat().st_size > 100_000
    assert stale.name == f".edited.tmp{proc.pid}.blend"
    blender_partial = stale.with_name(stale.name + "@")        # what a kill inside Blender's own write leaves
    blender_partial.write_bytes(b"partial")
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        in_progress = folder / f".other.tmp{sleeper.pid}.blend"   # a save that is still running: kept
        in_progress.write_bytes(b"busy")
        unrelated = folder / ".notes.tmp12.txt"
        unrelated.write_bytes(b"mine")
        src = tmp_path / "walk.npz"
        write_npz(walk_clip(2.0, 30.0), src)
        rc = run(["edit", src, "-i", "raise the left arm", "-o", folder / "next.blend", "--weights", tiny_weights,
                  "-q", "--steps", "1"])
        assert rc == 0, capsys.readouterr().err
        assert not stale.exists() and not blender_partial.exists()
        assert in_progress.exists() and unrelated.exists()
        assert sorted(p.name for p in folder.iterdir()) == sorted([".notes.tmp12.txt", in_progress.name, "next.blend"])
    finally:
        sleeper.kill()
        sleeper.wait()


@pytest.mark.parametrize("damage, needle", [
    ("nan_key", "rotation_quaternion[1] is nan at frame"),
    ("huge_location", "location[0] is 1e+30 at frame"),
    ("stray_key", "spans frames 1..50000000"),
])
def test_damaged_action_values_are_clear_errors(tmp_path, tiny_weights, capsys, damage, needle):
    """A .blend that opens but whose action holds nan/inf/huge keys or a stray far-away keyframe."""
    from motionrefit_addon.blender import blend_io
    from motionrefit_addon.blender.compat import action_fcurves
    obj, action = blend_io.build_rig_file(walk_clip(2.0, 30.0), "Walk")
    obj.animation_data.action = action
    curves = {(fc.data_path, fc.array_index): fc for fc in action_fcurves(action, obj)}
    if damage == "nan_key":
        fc = curves[('pose.bones["left_elbow"].rotation_quaternion', 1)]
        fc.keyframe_points[10].co = (fc.keyframe_points[10].co[0], float("nan"))
    elif damage == "huge_location":
        fc = curves[('pose.bones["pelvis"].location', 0)]
        fc.keyframe_points[3].co = (fc.keyframe_points[3].co[0], 1e30)
    else:
        fc = curves[('pose.bones["pelvis"].location', 0)]
        fc.keyframe_points.insert(50_000_000, 0.0)
    path = blend_io.save_blend_atomic(tmp_path / "damaged.blend")
    out = tmp_path / "o.npz"
    rc = run(["edit", path, "-i", "raise the left arm", "-o", out, "--weights", tiny_weights, "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert needle in err and "Action 'Walk'" in err, err
    assert "Traceback" not in err and "unexpected" not in err


def test_stale_temps_of_dead_processes_only_are_removed(tmp_path):
    """What a killed writer leaves (our ``.NAME.tmpPID.EXT``, Blender's ``@``/``1`` variants, USD's own
    ``.NAME.tmpPID.XXXXXX`` temporary of a layer) goes when its process is dead; a live process's, an output
    and other hidden files stay."""
    from motionrefit_addon.core.atomic import remove_stale_temps

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = [f".walk_s7.tmp{dead.pid}.usda", f".walk_s7.tmp{dead.pid}.AK8FWK", f".edit.tmp{dead.pid}.blend@",
             f".edit.tmp{dead.pid}.npz"]
    keep = [f".walk_s7.tmp{os.getpid()}.AK8FWK", f".walk_s7.tmp{dead.pid}.toolong7", "walk_s7.usda",
            f".notes.tmp{dead.pid}.txt", f".walk_s7.tmp{dead.pid}.ab-d_f"]
    for name in stale + keep:
        (tmp_path / name).write_bytes(b"x")
    removed = remove_stale_temps(tmp_path)
    assert sorted(p.name for p in removed) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep)
