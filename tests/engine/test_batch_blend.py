"""Batch with .blend inputs and outputs in local worker processes (real bpy in each, Blender 4.2 and 5.0)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from motionrefit_addon.cli import run

pytestmark = pytest.mark.blender


def test_blend_jobs_in_two_worker_processes(tmp_path, tiny_weights, capsys):
    import bpy
    from motionrefit_addon.blender import blend_io
    from motionrefit_addon.demo import walk_clip

    blend_io.build_rig_file(walk_clip(3.0, 30.0), "take_01")
    blend_io.save_blend_atomic(tmp_path / "take_01.blend")
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps([{"input": "*.blend", "instruction": ["wave", "kick"], "seed": [0, 1], "steps": 1,
                                 "output": "out/{stem}_{instruction}_s{seed}.blend"}]))
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "2", "-q"]) == 0
    assert "4 of 4 job(s) succeeded" in capsys.readouterr().out
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["take_01_kick_s0.blend", "take_01_kick_s1.blend", "take_01_wave_s0.blend", "take_01_wave_s1.blend"]
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out" / "take_01_kick_s1.blend"), load_ui=False)
    edited = bpy.data.actions["take_01 | kick"]
    assert edited["motionrefit"].to_dict()["settings"]["seed"] == 1
    assert set(a.name for a in bpy.data.actions) == {"take_01", "take_01 | kick"}
