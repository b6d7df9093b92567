"""BLD on real clips: hard/untouched joints bit for bit, soft strictly between, the root rule."""
from __future__ import annotations

import numpy as np
import pytest

from models.data.blend import BLD, blend_rotations, body_keypoints, joint_mask
from models.data.masks import MaskTable
from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.fk import keypoints
from motionrefit_addon.core.skeleton import JOINT_INDEX

ARM_HARD = ["right_shoulder", "right_elbow", "right_wrist"]
ARM_SOFT = ["right_collar", "spine3"]


def _pair(clip_by_id, a="dataset-2_walk_normal_001", b="dataset-2_wave-right-hand_normal_001", n=60):
    return clip_by_id[a].slice(0, n), clip_by_id[b].slice(0, n)


def test_hard_is_target_and_untouched_is_source_bit_for_bit(clip_by_id):
    src, tgt = _pair(clip_by_id)
    out = BLD(src, tgt, ARM_HARD, ARM_SOFT, 0.4)
    hard, soft = joint_mask(ARM_HARD), joint_mask(ARM_SOFT)
    rest = ~(hard | soft)
    assert np.array_equal(out.rotations[:, hard], tgt.rotations[:, hard])
    assert np.array_equal(out.rotations[:, rest], src.rotations[:, rest])
    assert np.array_equal(out.root_positions, src.root_positions)  # pelvis not hard: root from source


def test_soft_joints_lie_strictly_between(clip_by_id):
    src, tgt = _pair(clip_by_id)
    alpha = 0.3
    out = BLD(src, tgt, ARM_HARD, ARM_SOFT, alpha)
    for name in ARM_SOFT:
        j = JOINT_INDEX[name]
        full = Q.angle_between(src.rotations[:, j], tgt.rotations[:, j])
        moved = Q.angle_between(src.rotations[:, j], out.rotations[:, j])
        left = Q.angle_between(out.rotations[:, j], tgt.rotations[:, j])
        big = full > 1e-3
        assert big.sum() > 10
        assert np.all(moved[big] > 0) and np.all(moved[big] < full[big]) and np.all(left[big] < full[big])
        np.testing.assert_allclose(moved[big], alpha * full[big], rtol=1e-6, atol=1e-9)


def test_root_follows_the_lower_body_owner(clip_by_id):
    src, tgt = _pair(clip_by_id, "dataset-2_wave-right-hand_normal_001", "dataset-2_walk_normal_001")
    lower = MaskTable.load().parts["lower_body"]
    out = BLD(src, tgt, lower.hard_names, lower.soft_names, 0.5)
    assert np.array_equal(out.root_positions, tgt.root_positions)
    assert np.array_equal(out.rotations[:, 0], tgt.rotations[:, 0])
    upper = MaskTable.load().parts["upper_body"]
    out = BLD(src, tgt, upper.hard_names, upper.soft_names, 0.5)
    assert np.array_equal(out.root_positions, src.root_positions)
    assert np.array_equal(out.rotations[:, 0], src.rotations[:, 0])


def test_invalid_masks_are_refused(clip_by_id):
    src, tgt = _pair(clip_by_id)
    with pytest.raises(ValueError, match="pelvis cannot be soft"):
        BLD(src, tgt, ["left_hip"], ["pelvis"], 0.5)
    with pytest.raises(ValueError, match="both hard and soft"):
        BLD(src, tgt, ["spine3"], ["spine3"], 0.5)
    with pytest.raises(ValueError, match="equal length"):
        BLD(src, tgt.slice(0, 10), ARM_HARD, [], 0.5)
    with pytest.raises(KeyError, match="unknown SMPL-X joint"):
        joint_mask(["right_elbo"])


def test_batched_per_sample_masks_match_single_blends(clip_by_id):
    src, tgt = _pair(clip_by_id, n=32)
    table = MaskTable.load()
    parts = ["right_arm", "lower_body"]
    rot_s = np.stack([src.rotations[:16, :22], src.rotations[16:, :22]])
    rot_t = np.stack([tgt.rotations[:16, :22], tgt.rotations[16:, :22]])
    root_s = np.stack([src.root_positions[:16], src.root_positions[16:]])
    root_t = np.stack([tgt.root_positions[:16], tgt.root_positions[16:]])
    hard = np.stack([table.parts[p].hard for p in parts])[:, None]
    soft = np.stack([table.parts[p].soft for p in parts])[:, None]
    alpha = np.array([0.3, 0.6])[:, None, None]
    rot, root = blend_rotations(rot_s, rot_t, root_s, root_t, hard, soft, alpha)
    for i, p in enumerate(parts):
        r1, t1 = blend_rotations(rot_s[i], rot_t[i], root_s[i], root_t[i], table.parts[p].hard,
                                 table.parts[p].soft, float(alpha[i, 0, 0]))
        np.testing.assert_array_equal(rot[i], r1)
        np.testing.assert_array_equal(root[i], t1)


def test_batched_keypoints_equal_core_fk(clip_by_id):
    src, tgt = _pair(clip_by_id)
    out = BLD(src, tgt, ARM_HARD, ARM_SOFT, 0.5)
    np.testing.assert_allclose(body_keypoints(out.skeleton, out.rotations, out.root_positions), keypoints(out),
                               atol=1e-12)
