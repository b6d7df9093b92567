"""read_action / write_action against Blender's own pose evaluation (bpy 4.2 and 5.0)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import compat  # noqa: E402
from motionrefit_addon.blender.action_io import (EULER_ORDERS, axis_angle_to_quaternion,  # noqa: E402
                                                 euler_to_quaternion, read_action, write_action)
from motionrefit_addon.blender.neutral_rig import EXAMPLE_EXTRA_BONES, create_neutral_rig  # noqa: E402
from motionrefit_addon.blender.rig import RigError, detect_rig  # noqa: E402
from motionrefit_addon.core import quaternion as Q  # noqa: E402
from motionrefit_addon.core.clip import Clip  # noqa: E402
from motionrefit_addon.core.fk import joint_positions, keypoints  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_NAMES, KEYPOINT_NAMES, NUM_JOINTS, neutral_skeleton  # noqa: E402

pytestmark = pytest.mark.blender

FK_TOLERANCE = 1e-5     # metres, FK of the read clip vs Blender's evaluated pose
LOSSLESS = 1e-6         # read -> write -> read


def _transformed_rig(scene, naming, *, parent_empty=False, **kwargs):
    """A rig with a non-trivial object transform (and optionally a transformed parent empty)."""
    obj = create_neutral_rig(scene, name=f"rig-{naming}", naming=naming,
                             extra_bones=EXAMPLE_EXTRA_BONES, **kwargs)
    obj.location = (0.4, -1.3, 0.25)
    if naming == "mpi":
        obj.rotation_euler = (0.2, -0.1, 0.9)
        obj.scale = (1.15, 1.15, 1.15)
    else:  # keep the +90 X stand-up, turn it about Z and enlarge the 0.01 scale
        obj.rotation_euler = (math.pi / 2, 0.0, -0.6)
        obj.scale = (0.012, 0.012, 0.012)
    if parent_empty:
        empty = bpy.data.objects.new("holder", None)
        scene.collection.objects.link(empty)
        empty.location = (1.0, 2.0, -0.5)
        empty.rotation_euler = (0.0, 0.3, -0.4)
        empty.scale = (0.8, 0.8, 0.8)
        obj.parent = empty
    return obj


def _step(naming):
    return 0.15 if naming == "mpi" else 15.0


def _max_rotation_angle(a: Clip, b: Clip) -> float:
    return float(np.max(Q.angle_between(a.rotations, b.rotations)))


@pytest.mark.parametrize("naming", ["mpi", "meshcapade"])
def test_keypoints_match_blender_pose(empty_blend, naming, key_random_motion, blender_joint_positions):
    obj = _transformed_rig(empty_blend, naming, parent_empty=(naming == "mpi"))
    if naming == "meshcapade":
        empty_blend.unit_settings.scale_length = 0.5  # metres per Blender unit
    rng = np.random.default_rng(7)
    key_random_motion(obj, rng, frames=range(3, 30, 4), pelvis_step=_step(naming))
    root = obj.pose.bones["root"]
    for f in (5, 17):  # the root bone moves too
        root.location = tuple(rng.normal(size=3) * _step(naming))
        root.keyframe_insert("location", frame=f)
    clip = read_action(obj)
    rig = detect_rig(obj)
    assert clip.start_frame == 3 and clip.num_frames == 25
    assert clip.fps == pytest.approx(empty_blend.render.fps / empty_blend.render.fps_base)
    assert clip.meta["rig_variant"] == naming and clip.meta["action"] == obj.animation_data.action.name
    frames = clip.frame_numbers
    want = blender_joint_positions(obj, rig, frames)
    got = joint_positions(clip)
    err_all = np.abs(got - want).max()
    err_kp = np.abs(keypoints(clip) - blender_joint_positions(obj, rig, frames, KEYPOINT_NAMES)).max()
    print(f"\nFK vs Blender ({bpy.app.version_string}, {naming}): keypoints {err_kp:.2e} m, "
          f"all 55 joints {err_all:.2e} m")
    assert err_kp < FK_TOLERANCE and err_all < FK_TOLERANCE
    # The motion is non-trivial: joints move by decimetres and rotate by large angles.
    assert np.ptp(got, axis=0).max() > 0.2
    assert Q.angle_between(clip.rotations[0], Q.identity((NUM_JOINTS,))).max() > 1.0


@pytest.mark.parametrize("naming", ["mpi", "meshcapade"])
def test_read_write_read_is_lossless_and_blender_agrees(empty_blend, naming, key_random_motion,
                                                        blender_joint_positions, fcurve_snapshot):
    obj = _transformed_rig(empty_blend, naming)
    key_random_motion(obj, np.random.default_rng(11), frames=range(1, 21, 3), pelvis_step=_step(naming))
    source = obj.animation_data.action
    before = fcurve_snapshot(source, obj)
    clip = read_action(obj)
    edited = write_action(obj, clip, "edited")
    assert edited != source and obj.animation_data.action == edited
    assert source.use_fake_user and edited.use_fake_user
    if compat.HAS_SLOTTED_ACTIONS:
        assert obj.animation_data.action_slot == edited.slots[0]
        # One layer, one keyframe strip, the slot's channelbag (Blender's own helper made it on 5.0+).
        assert (compat.ENSURE_CHANNELBAG is not None) == (bpy.app.version >= (5, 0, 0))
        assert len(edited.layers) == 1 and len(edited.layers[0].strips) == 1
        bag = edited.layers[0].strips[0].channelbag(edited.slots[0])
        assert bag is not None and len(bag.fcurves) == len(compat.action_fcurves(edited, obj)) > 0
    # The source action is bit-identical.
    assert fcurve_snapshot(source, obj) == before
    again = read_action(obj)
    assert again.start_frame == clip.start_frame and again.num_frames == clip.num_frames
    assert _max_rotation_angle(again, clip) < LOSSLESS
    assert np.abs(again.root_positions - clip.root_positions).max() < LOSSLESS
    np.testing.assert_allclose(again.skeleton.offsets, clip.skeleton.offsets, atol=1e-12)
    # Every frame is keyed, LINEAR, on quaternion curves for all 55 joints + pelvis location.
    curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(edited, obj)}
    for joint in JOINT_NAMES:
        bone = detect_rig(obj).bone_names[joint]
        for c in range(4):
            fc = curves[(compat.bone_data_path(bone, "rotation_quaternion"), c)]
            assert len(fc.keyframe_points) == clip.num_frames
            assert fc.keyframe_points[0].interpolation == "LINEAR"
    assert (compat.bone_data_path("pelvis", "location"), 2) in curves
    assert not any("prop" in path for path, _ in curves)  # extra bones are left alone
    # Blender's evaluation of the written action is the clip.
    want = blender_joint_positions(obj, detect_rig(obj), clip.frame_numbers)
    assert np.abs(joint_positions(clip) - want).max() < FK_TOLERANCE
    # Reassigning the source gives the source motion back.
    obj.animation_data.action = source
    if compat.HAS_SLOTTED_ACTIONS:
        obj.animation_data.action_slot = source.slots[0]
    assert _max_rotation_angle(read_action(obj), clip) < LOSSLESS


def test_euler_and_axis_angle_rigs(empty_blend, key_random_motion, blender_joint_positions):
    obj = _transformed_rig(empty_blend, "mpi")
    modes = list(EULER_ORDERS) + ["AXIS_ANGLE", "QUATERNION"]
    for i, pb in enumerate(obj.pose.bones):
        pb.rotation_mode = modes[i % len(modes)]
    key_random_motion(obj, np.random.default_rng(5), frames=range(1, 16, 2))
    rig = detect_rig(obj)
    clip = read_action(obj)
    want = blender_joint_positions(obj, rig, clip.frame_numbers)
    assert np.abs(joint_positions(clip) - want).max() < FK_TOLERANCE
    edited = write_action(obj, clip, "edited")
    paths = {fc.data_path for fc in compat.action_fcurves(edited, obj)}
    for pb in obj.pose.bones:  # written in each bone's own rotation mode
        if pb.name in rig.extra_bones:
            continue
        prop = {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(
            pb.rotation_mode, "rotation_euler")
        assert compat.bone_data_path(pb.name, prop) in paths
    again = read_action(obj)
    assert _max_rotation_angle(again, clip) < LOSSLESS
    assert np.abs(joint_positions(again) - want).max() < FK_TOLERANCE


def test_rotation_mode_conversions_match_mathutils():
    from mathutils import Euler, Quaternion
    rng = np.random.default_rng(0)
    for order in EULER_ORDERS:
        e = rng.uniform(-3, 3, size=3)
        want = np.array(Euler(tuple(e), order).to_quaternion())
        got = euler_to_quaternion(e, order)
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-6, order
    aa = np.array([1.3, 0.2, -2.0, 0.7])
    want = np.array(Quaternion(tuple(aa[1:] / np.linalg.norm(aa[1:])), aa[0]))
    np.testing.assert_allclose(axis_angle_to_quaternion(aa), want, atol=1e-6)
    np.testing.assert_allclose(axis_angle_to_quaternion(np.array([0.7, 0, 0, 0])), [1, 0, 0, 0])


def test_clip_written_on_one_rig_poses_the_other_rig_identically(empty_blend, key_random_motion,
                                                                  blender_joint_positions):
    mpi = create_neutral_rig(empty_blend, name="mpi", naming="mpi")
    key_random_motion(mpi, np.random.default_rng(3), frames=range(1, 12, 5))
    clip = read_action(mpi)
    mc = create_neutral_rig(empty_blend, name="mc", naming="meshcapade", root_bone=False)
    write_action(mc, clip, "from-mpi")
    frames = clip.frame_numbers
    a = blender_joint_positions(mpi, detect_rig(mpi), frames)
    b = blender_joint_positions(mc, detect_rig(mc), frames)
    assert np.abs(a - b).max() < FK_TOLERANCE


def test_amass_root_key_is_folded_into_the_global_orientation(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    root = obj.pose.bones["root"]
    root.rotation_quaternion = (math.cos(-math.pi / 4), math.sin(-math.pi / 4), 0.0, 0.0)
    root.keyframe_insert("rotation_quaternion", frame=1)
    root.keyframe_insert("rotation_quaternion", frame=2)
    clip = read_action(obj)
    # -90 degrees about Blender X is -90 degrees about model X (the axis maps share X).
    want = Q.from_axis_angle(np.array([-math.pi / 2, 0.0, 0.0]))
    assert Q.angle_between(clip.rotations[:, 0], want).max() < 1e-6
    assert Q.angle_between(clip.rotations[:, 1:], Q.identity((1,))).max() < 1e-6


def test_frame_range_fps_and_missing_optional_joints(empty_blend, key_random_motion,
                                                     blender_joint_positions):
    empty_blend.render.fps, empty_blend.render.fps_base = 30, 1.001
    obj = create_neutral_rig(empty_blend, naming="meshcapade",
                             omit_joints=("jaw", "left_thumb1", "right_middle1"))
    key_random_motion(obj, np.random.default_rng(9), frames=(1, 10, 20), pelvis_step=10.0)
    clip = read_action(obj, frame_range=(5, 12))
    assert clip.start_frame == 5 and clip.num_frames == 8
    assert clip.fps == pytest.approx(30 / 1.001)
    rig = detect_rig(obj)
    joints = [j for j in JOINT_NAMES if j in rig.bone_names]
    idx = [JOINT_NAMES.index(j) for j in joints]
    want = blender_joint_positions(obj, rig, clip.frame_numbers, joints)
    assert np.abs(joint_positions(clip)[:, idx] - want).max() < FK_TOLERANCE
    missing = [JOINT_NAMES.index(j) for j in rig.missing_optional]
    assert Q.angle_between(clip.rotations[:, missing], Q.identity((1,))).max() < 1e-9
    write_action(obj, clip, "partial")  # writes only the bones the rig has
    assert _max_rotation_angle(read_action(obj), clip) < LOSSLESS


def test_clip_at_another_fps_is_resampled_to_the_scene(empty_blend):
    empty_blend.render.fps = 30
    obj = create_neutral_rig(empty_blend, naming="mpi")
    rng = np.random.default_rng(1)
    rot = Q.from_axis_angle(rng.uniform(-0.5, 0.5, size=(11, NUM_JOINTS, 3)))
    sk = neutral_skeleton()
    clip = Clip(10.0, sk, rot, np.tile(sk.offsets[0], (11, 1)), start_frame=1)  # 1 s at 10 fps
    write_action(obj, clip, "resampled")
    back = read_action(obj)
    # core.resample keeps times: frame 1 at 10 fps (0.1 s) is frame 3 at 30 fps.
    assert back.fps == 30 and back.num_frames == 31 and back.start_frame == 3
    assert Q.angle_between(back.rotations[::3], clip.rotations).max() < 1e-6


def test_bezier_interpolation_and_clear_errors(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    with pytest.raises(RigError, match="has no action"):
        read_action(obj)
    clip = Clip.rest(4, fps=empty_blend.render.fps)
    action = write_action(obj, clip, "rest", interpolation="BEZIER", assign=False)
    assert obj.animation_data is None or obj.animation_data.action is None
    fc = compat.action_fcurves(action, obj)[0]
    assert all(k.interpolation == "BEZIER" for k in fc.keyframe_points)
    with pytest.raises(ValueError, match="Unknown keyframe interpolation"):
        write_action(obj, clip, "bad", interpolation="SMOOTH")
    empty = bpy.data.actions.new("empty")
    obj.animation_data_create()
    obj.animation_data.action = empty
    with pytest.raises(RigError, match="has no keyframes on the SMPL-X bones"):
        read_action(obj)


def test_ten_second_clip_reads_and_writes_fast(empty_blend):
    empty_blend.render.fps = 30
    obj = create_neutral_rig(empty_blend, naming="meshcapade")
    rng = np.random.default_rng(2)
    F = 300
    sk = neutral_skeleton()
    rot = Q.from_axis_angle(rng.uniform(-0.6, 0.6, size=(F, NUM_JOINTS, 3)))
    root = sk.offsets[0] + np.cumsum(rng.normal(scale=0.01, size=(F, 3)), axis=0)
    write_action(obj, Clip(30.0, sk, rot, root, start_frame=1), "source")
    # CPU time, not wall time: the test machine's cores are shared with other jobs.
    t0, c0 = time.perf_counter(), time.process_time()
    clip = read_action(obj)
    t1, c1 = time.perf_counter(), time.process_time()
    write_action(obj, clip, "copy")
    t2, c2 = time.perf_counter(), time.process_time()
    print(f"\n10 s @ 30 fps on {bpy.app.version_string}: read {1e3 * (t1 - t0):.0f} ms "
          f"({1e3 * (c1 - c0):.0f} ms CPU), write {1e3 * (t2 - t1):.0f} ms ({1e3 * (c2 - c1):.0f} ms CPU)")
    assert clip.num_frames == F
    assert np.abs(clip.root_positions - root).max() < LOSSLESS
    assert (c2 - c0) < 1.0


def test_any_bone_axes_rolls_and_proportions(empty_blend, key_random_motion, blender_joint_positions):
    """A rig with its own proportions and bones pointing anywhere (FBX-style limb bones with
    rolls) reads and writes exactly: only ``matrix_local`` matters, not the add-ons' conventions."""
    from motionrefit_addon.blender.action_io import rig_skeleton
    from motionrefit_addon.core.skeleton import Skeleton
    rng = np.random.default_rng(21)
    base = neutral_skeleton()
    skeleton = Skeleton(base.offsets * rng.uniform(0.7, 1.3, size=(NUM_JOINTS, 1)), name="odd")
    obj = create_neutral_rig(empty_blend, name="odd", naming="mpi", skeleton=skeleton)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    for eb in obj.data.edit_bones:
        direction = rng.normal(size=3)
        eb.tail = tuple(np.array(eb.head) + 0.07 * direction / np.linalg.norm(direction))
        eb.roll = float(rng.uniform(-math.pi, math.pi))
    bpy.ops.object.mode_set(mode="OBJECT")
    obj.rotation_euler = (0.3, 0.2, -1.1)
    obj.location = (-0.5, 0.2, 0.1)
    rig = detect_rig(obj)
    assert rig.bone_axis == "mixed"
    np.testing.assert_allclose(rig_skeleton(obj, rig).offsets, skeleton.offsets, atol=1e-6)
    key_random_motion(obj, rng, frames=(1, 6, 11))
    action = obj.animation_data.action
    action.use_frame_range = True
    action.frame_start, action.frame_end = 2, 9
    clip = read_action(obj)
    assert clip.start_frame == 2 and clip.num_frames == 8  # the action's manual frame range
    want = blender_joint_positions(obj, rig, clip.frame_numbers)
    assert np.abs(joint_positions(clip) - want).max() < FK_TOLERANCE
    write_action(obj, clip, "odd-edit")
    assert np.abs(blender_joint_positions(obj, rig, clip.frame_numbers) - want).max() < FK_TOLERANCE


def test_source_interpolation_is_reused_on_request(empty_blend, key_random_motion):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    key_random_motion(obj, np.random.default_rng(4), frames=(1, 5))  # keyframe_insert: BEZIER
    clip = read_action(obj)
    edited = write_action(obj, clip, "same-ipo", interpolation="SOURCE")
    ipos = {k.interpolation for fc in compat.action_fcurves(edited, obj) for k in fc.keyframe_points}
    assert ipos == {"BEZIER"}
    write_action(obj, clip, "linear")  # now the assigned action is LINEAR
    again = write_action(obj, clip, "linear-again", interpolation="SOURCE")
    ipos = {k.interpolation for fc in compat.action_fcurves(again, obj) for k in fc.keyframe_points}
    assert ipos == {"LINEAR"}


def test_sparse_keys_and_modifiers_bake_exactly_like_evaluate(empty_blend, key_random_motion,
                                                              blender_joint_positions,
                                                              fcurve_snapshot, monkeypatch):
    from motionrefit_addon.blender import action_io
    obj = _transformed_rig(empty_blend, "mpi")
    key_random_motion(obj, np.random.default_rng(8), frames=range(1, 60, 7))
    action = obj.animation_data.action
    curves = compat.action_fcurves(action, obj)
    noisy = next(fc for fc in curves if fc.data_path.endswith('["left_elbow"].rotation_quaternion'))
    noisy.modifiers.new("NOISE").strength = 0.5
    before = fcurve_snapshot(action, obj)
    n_actions = len(bpy.data.actions)
    monkeypatch.setattr(action_io, "BAKE_THRESHOLD", 10 ** 9)
    evaluated = read_action(obj)
    monkeypatch.setattr(action_io, "BAKE_THRESHOLD", 0)
    baked = read_action(obj)
    np.testing.assert_array_equal(baked.rotations, evaluated.rotations)
    np.testing.assert_array_equal(baked.root_positions, evaluated.root_positions)
    assert len(bpy.data.actions) == n_actions and fcurve_snapshot(action, obj) == before
    assert len(noisy.modifiers) == 1
    want = blender_joint_positions(obj, detect_rig(obj), baked.frame_numbers)
    assert np.abs(joint_positions(baked) - want).max() < FK_TOLERANCE
