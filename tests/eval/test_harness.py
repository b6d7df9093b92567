"""Harness pieces: the MDM-BP mask rule, inpainting through the real sampler, scoring a real-data row."""
from __future__ import annotations

import numpy as np
import pytest

from models.eval.harness import keypoints_moved_by
from motionrefit_addon.core.skeleton import BODY_PARTS, KEYPOINT_NAMES


def test_left_arm_mask_moves_the_left_arm_chain_only():
    jm = np.zeros(22, bool)
    jm[list(BODY_PARTS["left_arm"])] = True
    moved = {KEYPOINT_NAMES[k] for k in np.flatnonzero(keypoints_moved_by(jm))}
    assert moved == {"left_collar", "left_shoulder", "left_elbow", "left_wrist", "left_index1", "left_ring1"}


def test_soft_joints_free_only_their_own_keypoint():
    hard = np.zeros(22, bool)
    hard[[0, *BODY_PARTS["left_leg"], *BODY_PARTS["right_leg"]]] = True
    soft = np.zeros(22, bool)
    soft[3] = True  # spine1
    moved = keypoints_moved_by(hard, soft)
    assert moved[3] and not moved[[6, 9, 12, 15, 16, 20]].any()


def test_lower_body_mask_frees_legs_and_pelvis_not_the_torso():
    jm = np.zeros(22, bool)
    jm[[0, *BODY_PARTS["left_leg"], *BODY_PARTS["right_leg"]]] = True
    moved = keypoints_moved_by(jm[None])[0]
    assert moved[0] and all(moved[list(BODY_PARTS["left_leg"])]) and all(moved[list(BODY_PARTS["right_leg"])])
    assert not moved[[3, 6, 9, 12, 15, 16, 20]].any()


@pytest.mark.torch
def test_inpainting_keeps_unmasked_keypoints_equal_to_the_source():
    torch = pytest.importorskip("torch")
    from motionrefit_addon.core.affect import hold_denoise_fn as inpainting_denoise_fn
    from models.networks import Denoiser, DenoiserConfig, numpy_denoise_fn
    from motionrefit_addon.core.canonical import canonicalize
    from motionrefit_addon.core.clip import Clip
    from motionrefit_addon.core.diffusion import NoiseSchedule
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.sampler import edit_keypoints
    from motionrefit_addon.core.settings import EditSettings
    from motionrefit_addon.core.skeleton import neutral_skeleton

    torch.set_num_threads(1)
    torch.manual_seed(0)
    dfn = numpy_denoise_fn(Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2)))
    rng = np.random.default_rng(0)
    src = canonicalize(keypoints(Clip.rest(16, 10.0, neutral_skeleton())) + rng.normal(scale=0.01, size=(16, 28, 3)))[0]
    norm = Normalizer((-1.0, -0.1, -1.0), (1.0, 2.0, 1.0))
    jm = np.zeros(22, bool)
    jm[list(BODY_PARTS["right_arm"])] = True
    regen = keypoints_moved_by(jm)
    for prediction in ("x0", "eps"):
        fn = inpainting_denoise_fn(dfn, ~regen, NoiseSchedule(), prediction)
        out = edit_keypoints(src, rng.normal(size=384).astype(np.float32), fn, None, norm, EditSettings(seed=1, steps=5), prediction=prediction)
        np.testing.assert_allclose(out[:, ~regen], src[:, ~regen], atol=1e-4)
        assert np.abs(out[2:, regen] - src[2:, regen]).max() > 1e-2


def test_regen_joints_from_sampler_details():
    from models.data.masks import MaskTable
    from models.eval.pipeline import regen_joints

    masks = MaskTable.load()
    hard, soft = regen_joints("body_part:wave-left-hand:left_arm", masks)
    assert hard[20] and not hard[21] and not (hard | soft)[4]
    hard, soft = regen_joints("style:old:upper", masks)
    assert hard[16] and hard[17] and not (hard | soft)[7]
    hard, soft = regen_joints("style:old:whole", masks)
    assert hard.all() and not soft.any()
    assert regen_joints("adjust:raise_arm:left:large", masks) is None
