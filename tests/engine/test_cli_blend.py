"""The CLI's .blend paths (real bpy, Blender 4.2 and 5.0): demo, edit .blend -> .blend/.usda/.npz,
--in-place, export-usd, import-bvh, armature/action selection errors."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[2]


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, tiny_weights):
    """`python -m motionrefit_addon demo` in a subprocess (the bpy-wheel door)."""
    out = tmp_path_factory.mktemp("demo")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-m", "motionrefit_addon", "demo", "--out", str(out), "--seconds", "3",
                           "--weights", str(tiny_weights)], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "edit" in done.stdout and "fit_s" in done.stdout
    return out


def _actions_of(path: Path) -> dict:
    """{action name: (frame range, custom 'motionrefit' dict or None)} of a .blend (opened here)."""
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    out = {}
    for a in bpy.data.actions:
        group = a.get("motionrefit")
        out[a.name] = (tuple(a.frame_range), group.to_dict() if group is not None else None)
    return out


def _read(path: Path, action: str | None = None):
    import bpy
    from motionrefit_addon.blender import blend_io
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    _, _, clip = blend_io.read_blend_clip(None, action)
    return clip


def test_demo_outputs(demo_dir):
    for name in ("demo_source.blend", "demo_edited.blend", "demo_edited.usda"):
        assert (demo_dir / name).stat().st_size > 1000
    actions = _actions_of(demo_dir / "demo_edited.blend")
    assert set(actions) == {"demo_walk", "demo_walk | raise the left arm higher"}
    meta = actions["demo_walk | raise the left arm higher"][1]
    assert meta["instruction"] == "raise the left arm higher" and meta["model_version"] == "tiny-random-test"
    assert list(_actions_of(demo_dir / "demo_source.blend")) == ["demo_walk"]


def test_edit_blend_to_blend_keeps_source(demo_dir, tmp_path, tiny_weights):
    from motionrefit_addon.cli import run
    src = demo_dir / "demo_source.blend"
    before = _sha(src)
    source_clip = _read(src)
    out = tmp_path / "edited.blend"
    assert run(["edit", src, "-i", "kick higher", "-o", out, "--weights", tiny_weights, "--frames", "20:60", "-q"]) == 0
    assert _sha(src) == before                                        # the input file is never touched
    assert sorted(_actions_of(out)) == ["demo_walk", "demo_walk | kick higher"]
    again_source = _read(out, "demo_walk")
    np.testing.assert_allclose(again_source.rotations, source_clip.rotations, atol=1e-6)
    edited = _read(out)                                               # the new action is assigned
    assert edited.start_frame == source_clip.start_frame and edited.num_frames == source_clip.num_frames
    ia, ib = 20 - source_clip.start_frame, 60 - source_clip.start_frame
    # outside the range the rotations are the original's (float32 F-curves; q and -q are the same
    # rotation: the writer keeps quaternion signs continuous through the edited range)
    from motionrefit_addon.core.quaternion import angle_between
    angles = angle_between(edited.rotations, source_clip.rotations)
    assert angles[:ia].max() < 1e-5 and angles[ib + 1:].max() < 1e-5
    assert angles[ia + 10:ib - 10].max() > 1e-2
    assert [p.name for p in tmp_path.iterdir()] == ["edited.blend"]  # no temp/backup files


def test_edit_blend_in_place_and_other_outputs(demo_dir, tmp_path, tiny_weights):
    from motionrefit_addon.cli import run
    work = tmp_path / "scene.blend"
    work.write_bytes((demo_dir / "demo_source.blend").read_bytes())
    assert run(["edit", work, "-i", "wave", "-o", work, "--weights", tiny_weights, "-q"]) == 2     # needs --in-place
    assert run(["edit", work, "-i", "wave", "--in-place", "--weights", tiny_weights, "-q"]) == 0
    assert sorted(_actions_of(work)) == ["demo_walk", "demo_walk | wave"]
    for suffix in (".usda", ".npz", ".bvh"):
        out = tmp_path / f"o{suffix}"
        assert run(["edit", work, "-i", "wave", "-o", out, "--action", "demo_walk", "--weights", tiny_weights,
                    "-q"]) == 0
        assert out.stat().st_size > 1000


def test_blend_selection_errors(demo_dir, tmp_path, tiny_weights, capsys):
    import bpy
    from motionrefit_addon.blender.blend_io import save_blend_atomic
    from motionrefit_addon.blender.neutral_rig import create_neutral_rig
    from motionrefit_addon.cli import run

    bpy.ops.wm.open_mainfile(filepath=str(demo_dir / "demo_source.blend"), load_ui=False)
    create_neutral_rig(bpy.context.scene, name="Second")
    two = save_blend_atomic(tmp_path / "two.blend")
    assert run(["edit", two, "-i", "wave", "-o", tmp_path / "o.npz", "--weights", tiny_weights]) == 1
    assert "several SMPL-X armatures" in capsys.readouterr().err
    assert run(["edit", two, "-i", "wave", "-o", tmp_path / "o.npz", "--object", "Second", "--weights", tiny_weights]) == 1
    assert "no action assigned" in capsys.readouterr().err
    assert run(["edit", two, "-i", "wave", "-o", tmp_path / "o.npz", "--object", "Nope", "--weights", tiny_weights]) == 1
    assert "no object named 'Nope'" in capsys.readouterr().err
    assert run(["edit", two, "-i", "wave", "-o", tmp_path / "o.npz", "--object", "Second", "--action", "demo_walk",
                "--weights", tiny_weights, "-q"]) == 0
    bpy.ops.wm.read_homefile(use_empty=True)
    empty = save_blend_atomic(tmp_path / "empty.blend")
    assert run(["edit", empty, "-i", "wave", "-o", tmp_path / "p.npz", "--weights", tiny_weights]) == 1
    assert "no SMPL-X armature" in capsys.readouterr().err


def test_export_usd_and_import_bvh(demo_dir, tmp_path):
    from pxr import Usd, UsdSkel

    from motionrefit_addon.cli import run
    from motionrefit_addon.core.fk import joint_positions
    from motionrefit_addon.demo import walk_clip
    from motionrefit_addon.io.bvh import write_bvh

    usd = tmp_path / "both.usda"
    assert run(["export-usd", demo_dir / "demo_edited.blend", "-o", usd, "--action", "demo_walk",
                "--action", "demo_walk | raise the left arm higher"]) == 0
    stage = Usd.Stage.Open(str(usd))
    assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]) == 2
    assert run(["export-usd", demo_dir / "demo_edited.blend", "-o", tmp_path / "x.usda", "--action", "Nope"]) == 1

    walk = walk_clip(2.0, 30.0)
    write_bvh(walk, tmp_path / "walk.bvh")
    assert run(["import-bvh", tmp_path / "walk.bvh", "-o", tmp_path / "walk.blend"]) == 0
    clip = _read(tmp_path / "walk.blend")
    assert clip.num_frames == walk.num_frames and clip.fps == 30.0 and clip.start_frame == 1
    err = np.abs(joint_positions(clip)[:, :22] - joint_positions(walk)[:, :22]).max()
    assert err < 2e-4                                                  # BVH text precision
    assert run(["import-bvh", tmp_path / "walk.bvh", "-o", tmp_path / "walk.npz"]) == 2


def test_import_bandai_bvh(bandai_bvh, tmp_path):
    from motionrefit_addon.cli import run
    src = bandai_bvh[0]
    assert run(["import-bvh", src, "-o", tmp_path / "bandai.blend"]) == 0
    clip = _read(tmp_path / "bandai.blend")
    assert clip.num_frames > 30 and clip.fps == 30.0


def test_input_defaults_to_the_open_blend(demo_dir, tmp_path, tiny_weights):
    """`blender -b FILE.blend --command motionrefit edit -i ... -o OUT`: INPUT is the open file."""
    import bpy
    from motionrefit_addon.cli import run
    bpy.ops.wm.open_mainfile(filepath=str(demo_dir / "demo_source.blend"), load_ui=False)
    assert run(["edit", "-i", "wave", "-o", tmp_path / "o.npz", "--weights", tiny_weights, "-q"]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(demo_dir / "demo_edited.blend"), load_ui=False)
    assert run(["export-usd", "-o", tmp_path / "o.usda"]) == 0
    assert (tmp_path / "o.npz").is_file() and (tmp_path / "o.usda").is_file()
    bpy.ops.wm.read_homefile(use_empty=True)
    assert run(["edit", "-i", "wave", "-o", tmp_path / "p.npz"]) == 2


def test_edit_variations_into_one_blend_and_in_place(demo_dir, tmp_path, tiny_weights):
    """--variations N: one .blend holds N new actions (each its seed, one run's group) next to the untouched source;
    --in-place writes them into the input itself."""
    import shutil

    from motionrefit_addon.cli import run
    src = demo_dir / "demo_source.blend"
    before = _sha(src)
    out = tmp_path / "variations.blend"
    assert run(["edit", str(src), "-i", "wave", "-o", str(out), "--seed", "4", "--variations", "3", "--steps", "2",
                "--weights", str(tiny_weights), "-q"]) == 0
    assert _sha(src) == before and not list(tmp_path.glob("variations_v*"))
    actions = _actions_of(out)
    names = [f"demo_walk | wave (v{k})" for k in (1, 2, 3)]
    assert set(actions) == {"demo_walk", *names} and actions["demo_walk"][1] is None
    metas = [actions[n][1] for n in names]
    assert [m["settings"]["seed"] for m in metas] == [4, 5, 6] and [m["variation"] for m in metas] == [1, 2, 3]
    assert len({m["variation_group"] for m in metas}) == 1 and not any(m["kept"] for m in metas)
    second = _read(out, names[1])
    single = tmp_path / "single.blend"
    assert run(["edit", str(src), "-i", "wave", "-o", str(single), "--seed", "5", "--steps", "2",
                "--weights", str(tiny_weights), "-q"]) == 0
    np.testing.assert_allclose(_read(single, "demo_walk | wave").rotations, second.rotations, atol=1e-6)

    inplace = tmp_path / "inplace.blend"
    shutil.copy(src, inplace)
    assert run(["edit", str(inplace), "-i", "kick", "--in-place", "--variations", "2", "--steps", "2",
                "--weights", str(tiny_weights), "-q"]) == 0
    assert set(_actions_of(inplace)) == {"demo_walk", "demo_walk | kick (v1)", "demo_walk | kick (v2)"}


def test_key_tolerance_options(demo_dir, tmp_path, tiny_weights, capsys):
    """``--key-tolerance``/``--key-tolerance-cm`` reach the writer (stored with the edit) and are checked."""
    from motionrefit_addon.cli import run
    src = demo_dir / "demo_source.blend"
    counts = {}
    for tol in ("0.2", "3"):
        out = tmp_path / f"tol{tol}.blend"
        assert run(["edit", src, "-i", "kick higher", "-o", out, "--weights", tiny_weights, "--frames", "20:60",
                    "--key-tolerance", tol, "--key-tolerance-cm", tol, "-q"]) == 0
        meta = _actions_of(out)["demo_walk | kick higher"][1]
        assert meta["settings"]["key_tolerance_deg"] == float(tol) == meta["settings"]["key_tolerance_cm"]
        keys = meta["keys"]
        assert keys["max_error_deg"] <= float(tol) and keys["max_error_cm"] <= float(tol)
        assert keys["range_frames"] == 41 and keys["range_keys"] < keys["range_keys_unreduced"]
        counts[tol] = keys["range_keys"]
    assert counts["0.2"] > counts["3"]
    capsys.readouterr()
    assert run(["edit", src, "-i", "kick", "-o", tmp_path / "x.blend", "--weights", tiny_weights,
                "--key-tolerance", "-1", "-q"]) == 2
    assert "--key-tolerance" in capsys.readouterr().err
