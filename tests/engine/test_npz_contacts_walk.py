"""io/npz.py round trips, core/contacts.py pinning, the procedural demo walk."""
from __future__ import annotations

import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.contacts import (ContactSettings, clean_foot_contacts, detect_contacts,
                                             foot_skating_m, LEGS)
from motionrefit_addon.core.fk import joint_positions, keypoints
from motionrefit_addon.core.skeleton import JOINT_INDEX, neutral_skeleton
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.npz import NpzError, read_npz, write_npz


@pytest.fixture(scope="module")
def walk():
    return walk_clip(4.0, 30.0)


@pytest.mark.parametrize("up", ["Z", "Y"])
def test_npz_round_trip(tmp_path, walk, up):
    path = write_npz(walk, tmp_path / "walk.npz", up_axis=up)
    back = read_npz(path)
    assert back.fps == walk.fps and back.num_frames == walk.num_frames
    assert back.skeleton == walk.skeleton
    np.testing.assert_allclose(joint_positions(back), joint_positions(walk), atol=1e-9)
    assert back.meta["up_axis"] == up


def test_npz_z_up_is_amass_convention(tmp_path, walk):
    """Z-up files keep trans = pelvis - rest pelvis in Z-up world; detection works without the key."""
    path = write_npz(walk, tmp_path / "w.npz", up_axis="Z")
    with np.load(path) as d:
        poses, trans = d["poses"], d["trans"]
        assert poses.shape == (walk.num_frames, 165)
    # pelvis world height (model y) is Z-up z
    np.testing.assert_allclose(trans[:, 2] + walk.skeleton.offsets[0][1] * 0 + walk.skeleton.offsets[0][2] * 0,
                               walk.root_positions[:, 1] - walk.skeleton.offsets[0][2], atol=1e-9)
    np.savez(tmp_path / "plain.npz", poses=poses, trans=trans, mocap_frame_rate=30.0)
    back = read_npz(tmp_path / "plain.npz")          # no offsets, no up_axis key: detected Z
    assert back.meta["up_axis"] == "Z"
    np.testing.assert_allclose(back.root_positions, walk.root_positions, atol=1e-9)


def test_npz_smplx_trans_convention(tmp_path):
    """pelvis = rest pelvis + trans, independent of the global orientation."""
    sk = neutral_skeleton()
    rot = np.zeros((3, 165))
    rot[:, 0:3] = [[0, 0, 0], [0.3, 0.1, -0.2], [1.0, 0.0, 0.0]]
    trans = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 0.2], [1.0, -0.1, 0.0]])
    np.savez(tmp_path / "m.npz", poses=rot, trans=trans, mocap_frame_rate=30, up_axis="Y")
    clip = read_npz(tmp_path / "m.npz")
    np.testing.assert_allclose(clip.root_positions, sk.offsets[0] + trans)


def test_npz_errors(tmp_path):
    np.savez(tmp_path / "bad.npz", poses=np.zeros((3, 10)), trans=np.zeros((3, 3)), mocap_frame_rate=30)
    with pytest.raises(NpzError, match="165"):
        read_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "nokey.npz", trans=np.zeros((3, 3)))
    with pytest.raises(NpzError, match="poses"):
        read_npz(tmp_path / "nokey.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(NpzError, match="cannot read"):
        read_npz(tmp_path / "junk.npz")


def test_walk_is_planted(walk):
    pos = joint_positions(walk)
    feet = pos[:, [JOINT_INDEX["left_foot"], JOINT_INDEX["right_foot"]], 1]
    assert abs(feet.min() - neutral_skeleton().rest_positions()[JOINT_INDEX["left_foot"], 1]) < 1e-6
    assert walk.root_positions[-1, 2] - walk.root_positions[0, 2] > 2.0       # walks forward along +Z
    assert foot_skating_m(keypoints(walk), walk.fps) < 0.03                    # planted (m/s while in contact)
    assert walk_clip(2.0, 30.0).num_frames == 61


def _wobble(kp, fps, joint_ids, amplitude=0.015, hz=1.2):
    """Add a horizontal back-and-forth slide to chosen joints (a skating generator's feet)."""
    out = kp.copy()
    t = np.arange(kp.shape[0]) / fps
    for j in joint_ids:
        out[:, j, 0] += amplitude * np.sin(2 * np.pi * hz * t)
    return out


def _skate_on(kp, fps, joint, contact):
    """Mean horizontal speed (m/s) of ``joint`` over frame pairs inside ``contact``."""
    both = contact[1:] & contact[:-1]
    step = np.linalg.norm(np.delete(np.diff(kp[:, joint], axis=0), 1, axis=1), axis=1)
    return float(step[both].mean() * fps)


def test_contacts_pin_sliding_feet(walk):
    kp = keypoints(walk)
    fps = walk.fps
    hip, knee, ankle, foot = LEGS["left"]
    truth = detect_contacts(kp[:, foot], fps)                  # the planted walk's own toe contacts
    assert truth.sum() > 20
    wobbly = _wobble(kp, fps, [knee, ankle, foot])
    before = _skate_on(wobbly, fps, foot, truth)
    cleaned, info = clean_foot_contacts(wobbly, fps, walk.skeleton)
    after = _skate_on(cleaned, fps, foot, truth)
    assert before > 0.05 and after < 0.35 * before, (before, after)
    assert foot_skating_m(cleaned, fps) < foot_skating_m(wobbly, fps)
    # where the leg was re-solved, its bone lengths are exactly the skeleton's
    sk = walk.skeleton
    solved = np.any(cleaned[:, ankle] != wobbly[:, ankle], axis=1)
    assert solved.sum() > 20
    np.testing.assert_allclose(np.linalg.norm(cleaned[solved, knee] - cleaned[solved, hip], axis=1), sk.bone_lengths[knee], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(cleaned[solved, ankle] - cleaned[solved, knee], axis=1), sk.bone_lengths[ankle], atol=1e-6)
    assert 0.0 < info["max_correction_m"] < 0.1
    # nothing but the legs moves
    others = [i for i in range(28) if i not in LEGS["left"][1:] and i not in LEGS["right"][1:]]
    np.testing.assert_array_equal(cleaned[:, others], wobbly[:, others])


def test_contacts_frame_mask_limits_changes(walk):
    kp = _wobble(keypoints(walk), walk.fps, list(LEGS["right"][1:]))
    mask = np.zeros(walk.num_frames, bool)
    mask[40:80] = True
    cleaned, _ = clean_foot_contacts(kp, walk.fps, walk.skeleton, frame_mask=mask)
    np.testing.assert_array_equal(cleaned[~mask], kp[~mask])


def test_detect_contacts_static_and_moving():
    fps = 30.0
    still = np.zeros((30, 3))
    assert detect_contacts(still, fps).all()
    moving = np.stack([np.arange(30) / fps * 1.0, np.zeros(30), np.zeros(30)], axis=1)   # 1 m/s
    assert not detect_contacts(moving, fps).any()
    high = still + np.array([0.0, 0.5, 0.0])
    high[:15, 1] = 0.0
    c = detect_contacts(high, fps, ContactSettings())
    assert c[:12].all() and not c[16:].any()


def test_clip_rebuild_keeps_rotations_bit_identical(walk):
    """Clip.with_ must not renormalise unit quaternions (temporal edits copy keys exactly)."""
    rng = np.random.default_rng(1)
    q = Q.normalize(rng.standard_normal((50, 55, 4)))
    clip = walk.slice(0, 50).with_(rotations=q)
    again = clip.with_(meta={"x": 1}).with_(start_frame=3)
    np.testing.assert_array_equal(again.rotations, clip.rotations)
    scaled = clip.with_(rotations=q * 2.0)          # non-unit input is still normalised
    np.testing.assert_allclose(np.linalg.norm(scaled.rotations, axis=-1), 1.0, atol=1e-12)
