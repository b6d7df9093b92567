"""BVH reading/writing (io/bvh.py) and the Bandai retarget (io/bandai.py) on real files."""
import shutil

import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.canonical import heading
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fit import bone_direction_errors
from motionrefit_addon.core.fk import joint_positions, keypoints
from motionrefit_addon.core.skeleton import JOINT_INDEX, Skeleton, neutral_skeleton
from motionrefit_addon.io.bandai import bandai_keypoints, bandai_labels, load_bandai_clip
from motionrefit_addon.io.bvh import BvhError, bvh_to_clip, euler_to_quaternions, parse_bvh, read_bvh, write_bvh

SMALL = """HIERARCHY
ROOT Base
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
  JOINT Arm
  {
    OFFSET 10 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 5 0 0
    }
  }
  JOINT Leg
  {
    OFFSET 0 -10 0
    CHANNELS 6 Xrotation Yrotation Zrotation Xposition Yposition Zposition
    JOINT Foot
    {
      OFFSET 0 0 4
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0 0 0 0 -10 0
1 2 3 90 0 0 0 0 90 0 0 0 0 -12 0
"""


def test_parse_small_hierarchy_and_fk():
    m = parse_bvh(SMALL)
    assert m.names == ("Base", "Arm", "Leg", "Foot") and m.parents == (-1, 0, 0, 2)
    assert m.channels[3] == () and m.end_sites[1].tolist() == [5, 0, 0] and m.end_sites[0] is None
    assert m.num_frames == 2 and np.isclose(m.fps, 25.0)
    pos, glob = m.forward_kinematics()
    # frame 0: zero rotations, root at its channels (0,0,0), children at the offsets
    assert np.allclose(pos[0], [[0, 0, 0], [10, 0, 0], [0, -10, 0], [0, -10, 4]])
    # frame 1: root at (1,2,3) turned 90 deg about Y: local +X -> world -Z, +Z -> +X;
    # Leg uses its position channels (0,-12,0) instead of the offset
    assert np.allclose(pos[1, 0], [1, 2, 3])
    assert np.allclose(pos[1, 1], [1, 2, 3 - 10])
    assert np.allclose(pos[1, 2], [1, 2 - 12, 3])
    assert np.allclose(pos[1, 3], [1 + 4, 2 - 12, 3])
    # Arm: Zrotation 90 applied inside the root's Y turn
    assert np.allclose(glob[1, 1], Q.to_matrix(Q.multiply(euler_to_quaternions([90, 0, 0], "YXZ"),
                                                           euler_to_quaternions([0, 0, 90], "ZXY"))))
    assert np.allclose(m.rest_positions(), [[1, 2, 3], [11, 2, 3], [1, -8, 3], [1, -8, 7]])


def test_two_roots_and_zero_channel_joints():
    text = """HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 3 Xposition Yposition Zposition
}
ROOT B
{
  OFFSET 1 0 0
  CHANNELS 3 Yrotation Xrotation Zrotation
  JOINT C
  {
    OFFSET 0 2 0
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.0333333
5 6 7 0 0 90
"""
    m = parse_bvh(text)
    assert m.parents == (-1, -1, 1) and m.channels[2] == ()
    pos, _ = m.forward_kinematics()
    assert np.allclose(pos[0], [[5, 6, 7], [1, 0, 0], [1 - 2, 0, 0]])  # B turned 90 deg about Z
    assert m.local_rotations().shape == (1, 3, 4)


def test_euler_order_convention():
    # "Zrotation Xrotation Yrotation" means R = Rz Rx Ry
    q = euler_to_quaternions(np.array([30.0, 40.0, 50.0]), "ZXY")
    rz, rx, ry = (Q.from_axis_angle(np.radians(a) * np.eye(3)[i]) for a, i in ((30, 2), (40, 0), (50, 1)))
    assert np.allclose(Q.to_matrix(q), Q.to_matrix(rz) @ Q.to_matrix(rx) @ Q.to_matrix(ry))


@pytest.mark.parametrize("broken, line, message", [
    (SMALL.replace("HIERARCHY", "HIERARCHIE"), 1, "expected 'HIERARCHY'"),
    (SMALL.replace("  OFFSET 10 0 0", "  OFFSET 10 0"), 8, "OFFSET needs 3 numbers"),
    (SMALL.replace("OFFSET 0 -10 0", "OFFSET 0 -1x 0"), 17, "non-numeric"),
    (SMALL.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"), 9, "says 4 channels but lists 3"),
    (SMALL.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Wrotation"), 9,
     "unknown channel 'Wrotation'"),
    (SMALL.replace("  JOINT Arm\n  {", "  JOINT Arm\n  ("), 7, "expected '{'"),
    (SMALL.replace("Frames: 2", "Frames: 3"), 26, "'Frames: 3' but the file holds 2"),
    (SMALL.replace("1 2 3 90 0 0 0 0 90 0 0 0 0 -12 0", "1 2 3 90 0 0 0 0 90 0 0 0 0 -12"), 29,
     "frame 1 has 14 values"),
    (SMALL.replace("1 2 3 90", "1 2 3 abc"), 29, "non-numeric value 'abc' in frame 1"),
    (SMALL.replace("Frame Time: 0.04", "Frame Time: 0"), 27, "frame time must be positive"),
    (SMALL.replace("Frame Time: 0.04", "FrameTime 0.04"), 27, "expected 'Frame Time"),
    (SMALL.split("MOTION")[0].rsplit("}", 1)[0], None, "unexpected end of file"),
    (SMALL.replace("  JOINT Leg", "  Bone Leg"), 15, "unexpected 'Bone'"),
])
def test_malformed_files_name_the_line(broken, line, message, tmp_path):
    path = tmp_path / "broken.bvh"
    path.write_text(broken)
    with pytest.raises(BvhError) as info:
        read_bvh(path)
    text = str(info.value)
    assert message in text and "broken.bvh" in text
    if line is not None:
        assert f"line {line}:" in text


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(BvhError, match="cannot read BVH file"):
        read_bvh(tmp_path / "nope.bvh")


def test_read_bandai_file(bandai_bvh):
    m = read_bvh(bandai_bvh[0])
    assert len(m.names) == 22 and m.names[:2] == ("joint_Root", "Hips")
    assert np.isclose(m.fps, 30.0, atol=1e-3)
    assert m.channels[1] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    pos, _ = m.forward_kinematics()
    # children sit at their offsets' distance from the parent in every frame
    par = np.array(m.parents[2:])
    lengths = np.linalg.norm(pos[:, 2:] - pos[:, par], axis=-1)
    assert np.allclose(lengths, np.linalg.norm(m.offsets[2:], axis=-1), atol=1e-3)
    assert 80 < np.median(pos[:, m.index("Hips"), 1]) < 110  # standing, centimetres, Y-up


def test_write_read_round_trip(bandai_bvh, tmp_path):
    clip = load_bandai_clip(bandai_bvh[3])
    path = write_bvh(clip, tmp_path / "body.bvh")
    back = bvh_to_clip(read_bvh(path))
    assert back.num_frames == clip.num_frames and np.isclose(back.fps, clip.fps, rtol=1e-6)
    assert np.allclose(back.skeleton.offsets[:22], clip.skeleton.offsets[:22], atol=1e-6)
    assert np.allclose(joint_positions(back)[:, :22], joint_positions(clip)[:, :22], atol=1e-5)
    # all 55 joints, with finger rotations, in metres
    rng = np.random.default_rng(0)
    rot = np.array(clip.rotations)
    rot[:, 22:] = Q.from_axis_angle(rng.uniform(-0.5, 0.5, (clip.num_frames, 33, 3)))
    full = clip.with_(rotations=rot)
    back = bvh_to_clip(read_bvh(write_bvh(full, tmp_path / "all.bvh", all_joints=True, scale=1.0)), scale=1.0)
    assert np.degrees(Q.angle_between(back.rotations, full.rotations)).max() < 1e-3
    assert np.allclose(joint_positions(back), joint_positions(full), atol=1e-6)
    with pytest.raises(BvhError, match="no 'pelvis' joint"):
        bvh_to_clip(parse_bvh(SMALL))


@pytest.mark.blender
def test_blender_imports_written_bvh(tmp_path):
    bpy = pytest.importorskip("bpy")
    from motionrefit_addon.core.axes import points_to_blender

    sk = neutral_skeleton()
    F = 12
    t = np.linspace(0, 1, F)[:, None]
    rot = Q.identity((F, 55))
    rot[:, JOINT_INDEX["left_shoulder"]] = Q.from_axis_angle(t * [0.0, 0.4, -1.2])
    rot[:, JOINT_INDEX["spine1"]] = Q.from_axis_angle(t * [0.3, 0.5, 0.0])
    rot[:, 0] = Q.from_axis_angle(t * [0.0, 1.5, 0.0])
    root = sk.offsets[0] + t * [0.5, 0.0, 1.0]
    clip = Clip(30.0, sk, rot, root)
    path = write_bvh(clip, tmp_path / "walk.bvh")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.import_anim.bvh(filepath=str(path), global_scale=0.01, rotate_mode="NATIVE",
                                     update_scene_fps=False, update_scene_duration=True)
    assert result == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj.type == "ARMATURE" and len(obj.pose.bones) == 22
    expected = points_to_blender(joint_positions(clip)[:, :22])
    scene = bpy.context.scene
    for f in (0, F // 2, F - 1):
        scene.frame_set(scene.frame_start + f)
        for j, name in ((0, "pelvis"), (JOINT_INDEX["left_elbow"], "left_elbow"),
                        (JOINT_INDEX["head"], "head"), (JOINT_INDEX["right_ankle"], "right_ankle")):
            head = obj.matrix_world @ obj.pose.bones[name].head
            assert np.allclose(np.array(head), expected[f, j], atol=1e-4), (f, name)


# ----------------------------------------------------------------------------- Bandai retarget

#: content/style combinations; the first take of each in the team's copy is used
PICKS = ("dataset-1_walk_normal", "dataset-1_punch_normal", "dataset-2_run_active",
         "dataset-2_wave-both-hands_elderly", "dataset-2_walk-turn-right_feminine")


@pytest.fixture(scope="module")
def picks(bandai_takes):
    paths = bandai_takes(PICKS)
    assert len(paths) >= 4, "expected the picked Bandai contents in the team's copy"
    return paths


def foot_heights(points: np.ndarray, left: int, right: int) -> float:
    """Median over frames of the lower foot point's height (y, metres) above the take's floor y=0."""
    return float(np.median(np.minimum(points[:, left, 1], points[:, right, 1])))


def test_labels_meta_and_rate(picks):
    for path in picks:
        clip = load_bandai_clip(path)
        dataset, content, style, take = path.stem.split("_")
        assert clip.meta == {"content": content, "style": style, "dataset": dataset, "take": take,
                             "source": str(path)}
        assert clip.fps == 30.0 and clip.start_frame == 0
        assert clip.skeleton == neutral_skeleton()


def test_labels_without_json_come_from_the_file_name(picks, tmp_path):
    copy = tmp_path / "data" / picks[0].name
    copy.parent.mkdir()
    shutil.copy(picks[0], copy)
    labels = bandai_labels(copy)
    assert labels["content"] == picks[0].stem.split("_")[1] and labels["source"] == str(copy)
    with pytest.raises(ValueError, match="not a Bandai file name"):
        bandai_labels(tmp_path / "walk.bvh")


@pytest.mark.parametrize("leg_scale", [1.0, 0.9])
def test_retarget_feet_directions_and_facing(picks, leg_scale):
    off = np.array(neutral_skeleton().offsets)
    for j in ("left_knee", "right_knee", "left_ankle", "right_ankle"):
        off[JOINT_INDEX[j]] *= leg_scale
    target = Skeleton(off, name=f"legs-{leg_scale}")
    for path in picks:
        motion = read_bvh(path)
        src_pos, _ = motion.forward_kinematics()
        src_pos = src_pos / 100.0
        clip = load_bandai_clip(path, skeleton=target)
        ours = joint_positions(clip)
        # feet: the source's Toes joints vs our left_foot/right_foot joints, both above y = 0
        src_feet = foot_heights(src_pos, motion.index("Toes_L"), motion.index("Toes_R"))
        our_feet = foot_heights(ours, JOINT_INDEX["left_foot"], JOINT_INDEX["right_foot"])
        assert abs(src_feet - our_feet) < 0.02, (path.name, src_feet, our_feet)
        # bone directions vs the source's mapped joints (eyes/knuckles included)
        src_kp = bandai_keypoints(motion, target)
        err = bone_direction_errors(src_kp, keypoints(clip))
        assert err.mean() <= 3.0, (path.name, err.mean())
        # faces where the source faces, frame by frame
        dyaw = np.angle(np.exp(1j * (heading(keypoints(clip)) - heading(src_kp))))
        assert np.degrees(np.abs(dyaw)).max() < 1.0


def test_bandai_world_is_model_space(picks):
    """Walking and running takes move along the body's facing (left x up, +Z at rest), eyes are in
    front of the head and the knuckles beyond the wrist, thumb side forward when hands hang."""
    for path in picks:
        clip = load_bandai_clip(path)
        kp = keypoints(clip)
        yaw = heading(kp)
        facing = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=-1)
        if clip.meta["content"] in ("walk", "run"):
            velocity = np.gradient(kp[:, 0], axis=0) * clip.fps
            assert np.mean(np.sum(velocity * facing, -1)) > 0.5  # m/s forward, not backwards
        eyes = 0.5 * (kp[:, 22] + kp[:, 23]) - kp[:, 15]
        assert np.mean(np.sum(eyes * facing, -1) > 0) > 0.95
        for wrist, elbow, index1, ring1 in ((20, 18, 24, 25), (21, 19, 26, 27)):
            forearm = kp[:, wrist] - kp[:, elbow]
            hand = 0.5 * (kp[:, index1] + kp[:, ring1]) - kp[:, wrist]
            cos = np.sum(forearm * hand, -1) / np.linalg.norm(forearm, axis=-1) / np.linalg.norm(hand, axis=-1)
            assert np.median(cos) > 0.7
            hanging = forearm[:, 1] / np.linalg.norm(forearm, axis=-1) < -0.9
            if hanging.sum() > 10:
                thumb_side = kp[hanging, index1] - kp[hanging, ring1]
                assert np.mean(np.sum(thumb_side * facing[hanging], -1) > 0) > 0.8
