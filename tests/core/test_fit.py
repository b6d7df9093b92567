"""fit_rotations: keypoints -> rotations, on real (retargeted Bandai) and synthetic motion."""
import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fit import _main as fit_main
from motionrefit_addon.core.fit import bone_direction_errors, fit_rotations
from motionrefit_addon.core.fk import forward_kinematics_arrays, keypoints
from motionrefit_addon.core.skeleton import (JOINT_INDEX, JOINT_NAMES, KEYPOINT_PARENTS, PARENTS, Skeleton,
                                             neutral_skeleton)
from motionrefit_addon.io.bandai import BANDAI_TO_SMPLX, bandai_keypoints, load_bandai_clip
from motionrefit_addon.io.bvh import read_bvh

#: content/style combinations; the first take of each in the team's copy is used
PICKS = ("dataset-1_kick_normal", "dataset-1_dance-short_normal", "dataset-2_walk-turn-left_normal",
         "dataset-2_raise-up-both-hands_elderly", "dataset-2_wave-left-hand_exhausted")
BODY_BONES = np.arange(1, 22)  # keypoint slots 1..21 (body bones), 22..27 eyes and knuckles


@pytest.fixture(scope="module")
def bandai_clips(bandai_takes):
    clips = [load_bandai_clip(p) for p in bandai_takes(PICKS)]
    assert len(clips) >= 3, "expected the picked Bandai clips in the team's copy"
    return clips


def other_proportions(seed: int) -> Skeleton:
    """The neutral skeleton with every bone scaled by a random factor in [0.85, 1.2] (directions kept)."""
    rng = np.random.default_rng(seed)
    off = np.array(neutral_skeleton().offsets)
    off[1:] *= rng.uniform(0.85, 1.2, (54, 1))
    return Skeleton(off, name=f"scaled-{seed}")


def rest_keypoints(skeleton=None):
    return keypoints(Clip.rest(1, skeleton=skeleton or neutral_skeleton()))


def test_same_skeleton_reproduces_real_motion(bandai_clips):
    for clip in bandai_clips:
        kp = keypoints(clip)
        fitted = fit_rotations(kp, clip.skeleton, fps=clip.fps)
        err = np.linalg.norm(keypoints(fitted) - kp, axis=-1)
        assert err.mean() <= 0.01 and err.mean() < 1e-6, err.mean()  # requirement 1 cm; exact in practice
        assert fitted.fps == clip.fps and fitted.num_frames == clip.num_frames
        assert np.allclose(fitted.root_positions, kp[:, 0])


def test_other_proportions_bone_directions(bandai_clips):
    neutral = neutral_skeleton()
    for seed, clip in enumerate(bandai_clips):
        source = other_proportions(seed)
        kp = keypoints(clip.with_(skeleton=source))
        fitted = fit_rotations(kp, neutral)
        err = bone_direction_errors(kp, keypoints(fitted))
        assert err.mean() <= 2.0 and err.max() < 1e-3, (err.mean(), err.max())
        # bone lengths are exactly the target's, whatever the input's
        pos, _ = forward_kinematics_arrays(neutral, fitted.rotations, fitted.root_positions)
        lengths = np.linalg.norm(pos[:, 1:] - pos[:, list(PARENTS[1:])], axis=-1)
        assert np.allclose(lengths, neutral.bone_lengths[1:], atol=1e-12)


def test_noisy_and_drifting_bone_lengths(bandai_clips):
    rng = np.random.default_rng(0)
    neutral = neutral_skeleton()
    clip = bandai_clips[0]
    kp = keypoints(clip)
    F = kp.shape[0]
    # drifting lengths: every bone's length wanders by up to +-15% over time, directions kept
    drift = 1.0 + 0.15 * np.sin(np.linspace(0, 6, F)[:, None] * rng.uniform(0.5, 2, 27) + rng.uniform(0, 6, 27))
    bones = kp[:, 1:] - kp[:, list(KEYPOINT_PARENTS[1:])]
    drifted = np.empty_like(kp)
    drifted[:, 0] = kp[:, 0]
    for k in range(1, 28):
        drifted[:, k] = drifted[:, KEYPOINT_PARENTS[k]] + bones[:, k - 1] * drift[:, k - 1:k]
    err = bone_direction_errors(drifted, keypoints(fit_rotations(drifted, neutral)))
    assert err.mean() <= 2.0 and err.max() < 1e-3
    # plus isotropic position noise (3 mm): the fit balances the children of multi-child joints
    noisy = drifted + rng.normal(scale=0.003, size=kp.shape)
    fitted = fit_rotations(noisy, neutral)
    err = bone_direction_errors(noisy, keypoints(fitted))
    assert err.mean() <= 2.0, err.mean()
    assert np.all(np.isfinite(fitted.rotations))


def global_steps(glob: np.ndarray) -> np.ndarray:
    """``(F-1, J)`` degrees each segment's global frame turns between consecutive frames."""
    rel = np.swapaxes(glob[:-1], -1, -2) @ glob[1:]
    return np.degrees(Q.angle_between(Q.from_matrix(rel), Q.identity(rel.shape[:-2])))


def test_no_flips_or_sign_jumps(bandai_takes):
    """On real motion (fast kicks, dances, waves) the fitted segments never turn much faster than
    the source's own segments: no 180-degree twist flips, no quaternion sign jumps."""
    neutral = neutral_skeleton()
    for path in bandai_takes(PICKS):
        motion = read_bvh(path)
        _, src_glob = motion.forward_kinematics()
        fitted = fit_rotations(bandai_keypoints(motion, neutral), neutral)
        q = fitted.rotations
        assert np.all(np.sum(q[1:] * q[:-1], -1) >= 0), "quaternion sign jump between frames"
        _, glob = forward_kinematics_arrays(neutral, q, fitted.root_positions, joints=22)
        ours = global_steps(glob)
        for j in range(1, 22):
            bandai = BANDAI_TO_SMPLX[JOINT_NAMES[j]][-1]
            excess = ours[:, j] - global_steps(src_glob[:, [motion.index(bandai)]])[:, 0]
            assert excess.max() < 60.0, (path.name, JOINT_NAMES[j], excess.max(), excess.argmax())
            assert np.percentile(excess, 99) < 15.0, (path.name, JOINT_NAMES[j])


def test_hinge_motion_recovers_original_rotations():
    """Knees bend about +X and elbows about their vertical axis: the fit finds the hips'/shoulders'
    twist from the bend plane and gives the knees/elbows pure hinge rotations."""
    sk = neutral_skeleton()
    F = 60
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2, F)[:, None]
    rot = Q.identity((F, 55))
    for j in ("left_hip", "right_hip", "left_shoulder", "right_shoulder", "left_collar", "spine1", "neck"):
        rot[:, JOINT_INDEX[j]] = Q.from_axis_angle(0.5 * np.sin(t * rng.uniform(1, 3, 3) + rng.uniform(0, 6, 3)))
    bend = np.radians(25 + 60 * (0.5 + 0.5 * np.sin(3 * t[:, 0])))  # 25..85 degrees
    for knee in ("left_knee", "right_knee"):
        rot[:, JOINT_INDEX[knee]] = Q.from_axis_angle(bend[:, None] * [1, 0, 0])
    rot[:, JOINT_INDEX["left_elbow"]] = Q.from_axis_angle(bend[:, None] * [0, -1, 0])
    rot[:, JOINT_INDEX["right_elbow"]] = Q.from_axis_angle(bend[:, None] * [0, 1, 0])
    clip = Clip(30, sk, rot, np.tile(sk.offsets[0], (F, 1)))
    fitted = fit_rotations(keypoints(clip), sk, reference=clip)
    _, g_true = forward_kinematics_arrays(sk, rot, clip.root_positions, joints=22)
    _, g_fit = forward_kinematics_arrays(sk, fitted.rotations, fitted.root_positions, joints=22)
    # the collar's and spine's own twists are not observable, so compare global frames
    for j in ("left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder",
              "left_elbow", "right_elbow"):
        rel = np.swapaxes(g_true[:, JOINT_INDEX[j]], 1, 2) @ g_fit[:, JOINT_INDEX[j]]
        ang = np.degrees(Q.angle_between(Q.from_matrix(rel), Q.identity((F,))))
        assert ang.max() < 1.0, (j, ang.max())
    knee_axis = Q.to_axis_angle(fitted.rotations[:, JOINT_INDEX["left_knee"]])
    assert np.allclose(knee_axis / np.linalg.norm(knee_axis, axis=-1, keepdims=True), [1, 0, 0], atol=1e-3)


def test_rest_keypoints_give_rest_pose_and_degenerate_inputs_stay_finite():
    sk = neutral_skeleton()
    rest = fit_rotations(rest_keypoints(sk), sk)
    # straight knees/elbows and the T-pose: nothing to twist, so every rotation is the identity
    assert np.degrees(Q.angle_between(rest.rotations[0], Q.identity((55,)))).max() < 1e-6
    # zero-length bones and a fully collapsed body
    kp = np.repeat(rest_keypoints(sk), 3, axis=0)
    kp[1, JOINT_INDEX["left_wrist"]] = kp[1, JOINT_INDEX["left_elbow"]]
    kp[1, JOINT_INDEX["right_knee"]] = kp[1, JOINT_INDEX["right_hip"]]
    kp[2] = 0.0
    out = fit_rotations(kp, sk)
    assert np.all(np.isfinite(out.rotations)) and np.all(np.isfinite(keypoints(out)))
    # a bone pointing exactly backwards (180 degrees from rest) is handled
    kp = rest_keypoints(sk).copy()
    arm = kp[0, JOINT_INDEX["left_elbow"]] - kp[0, JOINT_INDEX["left_shoulder"]]
    kp[0, JOINT_INDEX["left_elbow"]] = kp[0, JOINT_INDEX["left_shoulder"]] - arm
    out = fit_rotations(kp, sk)
    err = bone_direction_errors(kp, keypoints(out))
    assert np.all(np.isfinite(out.rotations)) and err[0, JOINT_INDEX["left_elbow"] - 1] < 1e-6


def test_reference_fills_undetermined_joints_and_argument_errors():
    sk = neutral_skeleton()
    F = 5
    ref_rot = Q.identity((F, 55))
    fingers = [JOINT_INDEX["left_index2"], JOINT_INDEX["jaw"], JOINT_INDEX["right_thumb3"], JOINT_INDEX["left_foot"]]
    ref_rot[:, fingers] = Q.from_axis_angle(np.array([0.3, -0.2, 0.1]))
    reference = Clip(24.0, sk, ref_rot, np.tile(sk.offsets[0], (F, 1)), meta={"source": "x"})
    kp = np.repeat(rest_keypoints(sk), F, axis=0)
    out = fit_rotations(kp, sk, reference=reference)
    assert np.allclose(out.rotations[:, fingers], ref_rot[:, fingers])
    assert out.fps == 24.0 and out.meta == {"source": "x"}
    plain = fit_rotations(kp, sk)
    assert plain.fps == 1.0 and np.allclose(plain.rotations[:, fingers], Q.identity((F, 4)))
    assert fit_rotations(kp, sk, fps=10.0).fps == 10.0
    with pytest.raises(ValueError, match="reference clip has 5 frames"):
        fit_rotations(kp[:3], sk, reference=reference)
    with pytest.raises(ValueError, match=r"\(frames, 28, 3\)"):
        fit_rotations(kp[:, :22], sk)
    bad = kp.copy()
    bad[2, 4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_rotations(bad, sk)


def test_reference_twist_used_where_keypoints_leave_it_open():
    """An ankle's twist about the foot bone is invisible in the keypoints: with a reference clip
    it is the reference's, without one it is zero."""
    sk = neutral_skeleton()
    F = 10
    rot = Q.identity((F, 55))
    twist = np.linspace(0.1, 0.6, F)[:, None]
    ankles = [JOINT_INDEX["left_ankle"], JOINT_INDEX["right_ankle"]]
    for ankle, foot in zip(ankles, (JOINT_INDEX["left_foot"], JOINT_INDEX["right_foot"])):
        rot[:, ankle] = Q.from_axis_angle(twist * sk.offsets[foot] / np.linalg.norm(sk.offsets[foot]))
    clip = Clip(30, sk, rot, np.tile(sk.offsets[0], (F, 1)))
    kp = keypoints(clip)
    assert np.allclose(kp, keypoints(Clip.rest(F, skeleton=sk)))  # pure twists: same keypoints
    with_ref = fit_rotations(kp, sk, reference=clip)
    assert np.degrees(Q.angle_between(with_ref.rotations[:, ankles], rot[:, ankles])).max() < 1e-6
    without = fit_rotations(kp, sk)
    assert np.degrees(Q.angle_between(without.rotations[:, ankles], Q.identity((F, 2)))).max() < 1e-6


def test_refinement_balances_noisy_multi_child_joints():
    """With noisy eyes/knuckles/collars the least-squares refinement is at least as good as the
    plain two-vector frames on the children of the multi-child joints."""
    rng = np.random.default_rng(5)
    sk = neutral_skeleton()
    kp = np.repeat(rest_keypoints(sk), 200, axis=0) + rng.normal(scale=0.004, size=(200, 28, 3))
    multi_child = [1, 2, 3, 12, 13, 14, 22, 23, 24, 25, 26, 27]  # slots whose parent has several children
    e0 = bone_direction_errors(kp, keypoints(fit_rotations(kp, sk, iterations=0)))[:, [s - 1 for s in multi_child]]
    e8 = bone_direction_errors(kp, keypoints(fit_rotations(kp, sk, iterations=8)))[:, [s - 1 for s in multi_child]]
    assert np.mean(e8 ** 2) < np.mean(e0 ** 2)


def test_bench_command_prints_frames_per_second(capsys):
    assert fit_main(["--bench", "--frames", "300"]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and float(out.split(":")[1].split()[0].replace(",", "")) > 0
