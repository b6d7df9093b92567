"""Fixtures for the UI / operator / extension tests (real ``bpy``, the add-on registered once).

The add-on is registered directly (``motionrefit_addon.register()``) once per session; every
test starts from an empty file. ``tiny_weights`` is the engine's committed random-weight model
(the real weights are used once they ship).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
TINY_WEIGHTS = REPO / "tests" / "engine" / "data" / "tiny_weights"


@pytest.fixture(scope="session")
def bpy_module():
    return pytest.importorskip("bpy")


@pytest.fixture(scope="session")
def registered_addon(bpy_module):
    """The add-on registered for the whole session (unregistered at the end)."""
    import motionrefit_addon
    already = hasattr(bpy_module.types.Scene, "motionrefit")
    if not already:
        motionrefit_addon.register()
    yield motionrefit_addon
    if not already and hasattr(bpy_module.types.Scene, "motionrefit"):
        motionrefit_addon.unregister()


@pytest.fixture
def empty_scene(registered_addon, bpy_module):
    bpy = bpy_module
    bpy.ops.wm.read_homefile(use_empty=True)
    rt = bpy.context.window_manager.motionrefit_runtime
    rt.running, rt.progress, rt.last_message, rt.cancel_requested = False, 0.0, "", False
    yield bpy.context.scene
    bpy.ops.wm.read_homefile(use_empty=True)


@pytest.fixture(scope="session")
def tiny_weights() -> Path:
    if not (TINY_WEIGHTS / "manifest.json").is_file():
        pytest.fail(f"the engine's tiny test weights are missing: {TINY_WEIGHTS}/manifest.json "
                    "(regenerate with `.venv/bin/python tests/engine/tiny_weights.py tests/engine/data/tiny_weights`)")
    return TINY_WEIGHTS


def random_clip(frames: int = 60, seed: int = 0, start: int = 1, fps: float = 30.0):
    """A smooth random motion on the neutral skeleton (model space)."""
    from motionrefit_addon.core import quaternion as Q
    from motionrefit_addon.core.clip import Clip
    from motionrefit_addon.core.skeleton import neutral_skeleton
    rng = np.random.default_rng(seed)
    sk = neutral_skeleton()
    t = np.linspace(0.0, 1.0, frames)[:, None, None]
    axes = rng.normal(size=(1, 55, 3)) * 0.4
    wobble = rng.normal(size=(1, 55, 3)) * 0.3
    rot = Q.from_axis_angle(axes * np.sin(2 * np.pi * t) + wobble * t)
    root = sk.offsets[0] + np.concatenate([np.linspace(0, 1.0, frames)[:, None] * [0.0, 0.0, 1.0]], 0)
    return Clip(fps, sk, rot, root + rng.normal(size=(frames, 3)) * 0.005, start_frame=start)


@pytest.fixture
def rig_with_action(empty_scene, bpy_module):
    """``(armature, source action)``: the neutral MPI rig keyed with a 60-frame random motion, active."""
    from motionrefit_addon.blender.action_io import write_action
    from motionrefit_addon.blender.neutral_rig import create_neutral_rig
    bpy = bpy_module
    empty_scene.render.fps = 30
    obj = create_neutral_rig(empty_scene)
    action = write_action(obj, random_clip(), "Walk")
    bpy.context.view_layer.objects.active = obj
    return obj, action
