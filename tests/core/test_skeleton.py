"""The neutral skeleton: Bandai bone lengths, standing on the floor, documented eye/knuckle offsets."""
import numpy as np
import pytest

from motionrefit_addon.core.skeleton import (EVAL24, JOINT_INDEX, JOINT_NAMES, KEYPOINT_JOINTS, KEYPOINT_NAMES,
                                             KEYPOINT_PARENTS, NAME_ALIASES, PARENTS, Skeleton,
                                             neutral_skeleton)
from motionrefit_addon.io.bvh import read_bvh

#: SMPL-X joint -> (Bandai joint, fraction of its bone): the neutral bone to the SMPL-X joint's
#: parent has the length of that Bandai bone times the fraction (spine2 halves the Chest bone).
MAPPED_BONES = {
    "left_hip": ("UpperLeg_L", 1.0), "right_hip": ("UpperLeg_R", 1.0),
    "left_knee": ("LowerLeg_L", 1.0), "right_knee": ("LowerLeg_R", 1.0),
    "left_ankle": ("Foot_L", 1.0), "right_ankle": ("Foot_R", 1.0),
    "left_foot": ("Toes_L", 1.0), "right_foot": ("Toes_R", 1.0),
    "spine1": ("Spine", 1.0), "spine2": ("Chest", 0.5), "spine3": ("Chest", 0.5),
    "neck": ("Neck", 1.0), "head": ("Head", 1.0),
    "left_collar": ("Shoulder_L", 1.0), "right_collar": ("Shoulder_R", 1.0),
    "left_shoulder": ("UpperArm_L", 1.0), "right_shoulder": ("UpperArm_R", 1.0),
    "left_elbow": ("LowerArm_L", 1.0), "right_elbow": ("LowerArm_R", 1.0),
    "left_wrist": ("Hand_L", 1.0), "right_wrist": ("Hand_R", 1.0),
}


def test_tree_tables_are_consistent():
    assert len(JOINT_NAMES) == len(PARENTS) == 55
    assert all(p < j for j, p in enumerate(PARENTS))  # parents precede children
    assert KEYPOINT_JOINTS == tuple(range(22)) + (23, 24, 25, 34, 40, 49)
    assert KEYPOINT_NAMES[22:] == ("left_eye_smplhf", "right_eye_smplhf", "left_index1", "left_ring1",
                                   "right_index1", "right_ring1")
    for k, j in enumerate(KEYPOINT_JOINTS):
        if k:
            assert KEYPOINT_JOINTS[KEYPOINT_PARENTS[k]] == PARENTS[j]
    assert [KEYPOINT_NAMES[k] for k in EVAL24[22:]] == ["left_index1", "right_index1"]
    assert NAME_ALIASES["left_eye_smplhf"] == ("left_eye",)


def test_skeleton_validation():
    with pytest.raises(ValueError, match="55, 3"):
        Skeleton(np.zeros((22, 3)))
    bad = np.array(neutral_skeleton().offsets)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Skeleton(bad)
    sk = neutral_skeleton()
    assert sk == Skeleton(np.array(sk.offsets)) and hash(sk) == hash(Skeleton(np.array(sk.offsets)))


def test_neutral_bone_lengths_match_bandai_bvh(bandai_bvh):
    sk = neutral_skeleton()
    files = [bandai_bvh[0], bandai_bvh[len(bandai_bvh) // 2], bandai_bvh[-1]]  # both datasets
    for path in files:
        bvh = read_bvh(path)
        for smplx, (bandai, frac) in MAPPED_BONES.items():
            source = frac * np.linalg.norm(bvh.offsets[bvh.index(bandai)]) / 100.0
            ours = sk.bone_lengths[JOINT_INDEX[smplx]]
            assert abs(source - ours) < 1e-3, f"{smplx}: {ours:.4f} m vs Bandai {bandai} {source:.4f} m"


def test_neutral_rest_pose_stands_on_the_floor():
    pos = neutral_skeleton().rest_positions()
    lowest = pos[:, 1].min()
    assert 0.0 <= lowest < 0.05, lowest
    assert np.argmin(pos[:, 1]) in (JOINT_INDEX["left_foot"], JOINT_INDEX["right_foot"])
    for side in ("left", "right"):
        ankle = pos[JOINT_INDEX[f"{side}_ankle"]]
        foot = pos[JOINT_INDEX[f"{side}_foot"]]
        assert 0.05 < ankle[1] < 0.12 and foot[2] > ankle[2] + 0.08  # toes point forward (+Z)
    # T-pose: symmetric, left = +X, arms horizontal, head above everything else of the body
    mirror = pos * [-1, 1, 1]
    for j, name in enumerate(JOINT_NAMES):
        other = name.replace("left", "right") if "left" in name else name.replace("right", "left")
        assert np.allclose(pos[JOINT_INDEX[other]], mirror[j], atol=1e-9), name
    assert pos[JOINT_INDEX["left_wrist"], 0] > 0.5
    assert np.isclose(pos[JOINT_INDEX["left_wrist"], 1], pos[JOINT_INDEX["left_shoulder"], 1])
    assert pos[JOINT_INDEX["head"], 1] > pos[JOINT_INDEX["neck"], 1] > pos[JOINT_INDEX["spine3"], 1]


def test_eye_and_knuckle_offsets_where_documented():
    sk = neutral_skeleton()
    off, pos = sk.offsets, sk.rest_positions()
    for side, s in (("left", 1), ("right", -1)):
        eye = off[JOINT_INDEX[f"{side}_eye_smplhf"]]
        assert np.allclose(eye, [s * 0.032, 0.055, 0.085])  # in front of and above the head joint
        index1, ring1 = off[JOINT_INDEX[f"{side}_index1"]], off[JOINT_INDEX[f"{side}_ring1"]]
        for knuckle in (index1, ring1):
            assert 0.08 < s * knuckle[0] < 0.1 and knuckle[1] == 0.0  # ~9 cm along the arm, palm plane
        assert index1[2] > 0 > ring1[2]  # index on the thumb (+Z, forward) side in the T-pose
        # eyes and knuckles are children of head / wrists
        assert PARENTS[JOINT_INDEX[f"{side}_eye_smplhf"]] == JOINT_INDEX["head"]
        assert PARENTS[JOINT_INDEX[f"{side}_index1"]] == JOINT_INDEX[f"{side}_wrist"]
    assert pos[JOINT_INDEX["left_eye_smplhf"], 1] > pos[JOINT_INDEX["head"], 1]
