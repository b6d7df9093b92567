"""Fixtures for the Blender-layer tests (real ``bpy``; nothing is registered).

Every test starts from an empty file (``read_homefile(use_empty=True)``); the root
``tests/conftest.py`` has already pointed Blender's user folders at a temporary directory.
"""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from motionrefit_addon.core import quaternion as Q  # noqa: E402
from motionrefit_addon.core.axes import MODEL_FROM_BLENDER  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_NAMES  # noqa: E402


@pytest.fixture(autouse=True)
def empty_blend():
    """An empty Blender file for each test; yields the scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy.context.scene
    bpy.ops.wm.read_homefile(use_empty=True)


def key_random_motion(obj, rng: np.random.Generator, frames, *, max_angle: float = 0.8,
                      pelvis_step: float = 0.15, bones=None) -> None:
    """Key random rotations (in each pose bone's own rotation mode) on ``frames`` for ``bones``
    (default: every pose bone, extras and ``root`` included) and a random pelvis location,
    one ``keyframe_insert`` at a time like the SMPL-X add-ons do. ``pelvis_step`` is in the
    rig's units (metres for MPI rigs)."""
    names = [pb.name for pb in obj.pose.bones] if bones is None else list(bones)
    for f in frames:
        for name in names:
            pb = obj.pose.bones[name]
            q = Q.from_axis_angle(rng.uniform(-1, 1, size=3) * max_angle)
            mode = pb.rotation_mode
            if mode == "QUATERNION":
                pb.rotation_quaternion = q * rng.uniform(0.5, 2.0)  # Blender normalises
                pb.keyframe_insert("rotation_quaternion", frame=f, group=name)
            elif mode == "AXIS_ANGLE":
                aa = Q.to_axis_angle(q)
                angle = float(np.linalg.norm(aa))
                axis = aa / max(angle, 1e-12) * rng.uniform(0.5, 2.0)  # unnormalised axis
                pb.rotation_axis_angle = (angle, *axis)
                pb.keyframe_insert("rotation_axis_angle", frame=f, group=name)
            else:
                pb.rotation_euler = tuple(rng.uniform(-1, 1, size=3) * max_angle)
                pb.keyframe_insert("rotation_euler", frame=f, group=name)
        pelvis = next(n for n in names if n.endswith("pelvis"))
        obj.pose.bones[pelvis].location = tuple(rng.normal(size=3) * pelvis_step)
        obj.pose.bones[pelvis].keyframe_insert("location", frame=f, group=pelvis)


def blender_joint_positions(obj, rig, frames, joints=JOINT_NAMES) -> np.ndarray:
    """``(F, J, 3)`` Blender's own evaluated pose-bone heads (world, converted to model space,
    metres) of ``joints`` present in ``rig``, at each frame in ``frames`` (via ``frame_set``)."""
    scene = bpy.context.scene
    names = [rig.bone_names[j] for j in joints]
    out = np.empty((len(frames), len(names), 3))
    for k, f in enumerate(frames):
        scene.frame_set(int(f))
        mw = np.array(obj.matrix_world)
        heads = np.array([obj.pose.bones[n].head[:] for n in names])
        world = heads @ mw[:3, :3].T + mw[:3, 3]
        out[k] = world @ MODEL_FROM_BLENDER.T * rig.scene_unit_scale
    return out


def fcurve_snapshot(action, obj) -> dict:
    """``{(data_path, index): bytes}`` of every key's co, handles and interpolation."""
    from motionrefit_addon.blender import compat
    snap = {}
    for fc in compat.action_fcurves(action, obj):
        n = len(fc.keyframe_points)
        parts = []
        for prop, width, dtype in (("co", 2, np.float32), ("handle_left", 2, np.float32),
                                   ("handle_right", 2, np.float32), ("interpolation", 1, np.int32)):
            buf = np.empty(n * width, dtype=dtype)
            fc.keyframe_points.foreach_get(prop, buf)
            parts.append(buf.tobytes())
        snap[(fc.data_path, fc.array_index)] = b"|".join(parts)
    return snap


# The helpers as fixtures, so test modules need no import of this conftest.
@pytest.fixture(name="key_random_motion")
def _key_random_motion_fixture():
    return key_random_motion


@pytest.fixture(name="blender_joint_positions")
def _blender_joint_positions_fixture():
    return blender_joint_positions


@pytest.fixture(name="fcurve_snapshot")
def _fcurve_snapshot_fixture():
    return fcurve_snapshot
