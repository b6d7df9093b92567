"""FK, resampling, canonical window frame, normaliser and window arithmetic (lead's core)."""
import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.canonical import canonicalize, heading, window_frame, yaw_matrix
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fk import forward_kinematics_arrays, joint_positions, keypoints
from motionrefit_addon.core.normalize import FEATURES, MARGIN, Normalizer
from motionrefit_addon.core.resample import (resample_clip, resample_keypoints, resample_rotations,
                                             resampled_length)
from motionrefit_addon.core.skeleton import JOINT_INDEX, KEYPOINT_JOINTS, neutral_skeleton
from motionrefit_addon.core.windows import (CONTEXT, STRIDE, WINDOW, num_windows, pad_to_windows,
                                            padded_length, progress_indicators, window_starts)


def smooth_clip(frames=90, fps=30.0, seed=0, amp=0.5):
    """A smooth synthetic clip: every joint oscillates, the root walks along +Z."""
    rng = np.random.default_rng(seed)
    sk = neutral_skeleton()
    t = (np.arange(frames) / fps)[:, None, None]
    aa = rng.uniform(0.1, amp, (1, 55, 3)) * np.sin(t * rng.uniform(0.5, 2.0, (1, 55, 3))
                                                  + rng.uniform(0, 2 * np.pi, (1, 55, 3)))
    root = sk.offsets[0] + np.stack([0.1 * np.sin(t[:, 0, 0]), 0.02 * np.cos(3 * t[:, 0, 0]),
                                     1.2 * t[:, 0, 0]], axis=-1)
    return Clip(fps, sk, Q.from_axis_angle(aa), root)


def test_fk_of_rest_clip_is_rest_positions():
    clip = Clip.rest(4)
    pos = joint_positions(clip)
    assert np.allclose(pos, clip.skeleton.rest_positions()[None])
    assert np.allclose(keypoints(clip), clip.skeleton.rest_positions()[list(KEYPOINT_JOINTS)][None])


def test_fk_vectorised_equals_per_frame_and_known_rotation():
    clip = smooth_clip(20)
    pos, glob = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions)
    for f in (0, 7, 19):
        p1, g1 = forward_kinematics_arrays(clip.skeleton, clip.rotations[f:f + 1], clip.root_positions[f:f + 1])
        assert np.allclose(p1[0], pos[f]) and np.allclose(g1[0], glob[f])
    # the prefix option computes the same first joints
    p22, _ = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions, joints=22)
    assert np.allclose(p22, pos[:, :22])
    # bones keep their rest lengths under any rotation
    par = np.array(clip.skeleton.parents[1:])
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, par], axis=-1)
    assert np.allclose(lengths, clip.skeleton.bone_lengths[1:])
    # lifting the left shoulder by -90 degrees about Z points the left arm straight down
    rot = Q.identity((1, 55))
    rot[0, JOINT_INDEX["left_shoulder"]] = Q.from_axis_angle(np.array([0, 0, -np.pi / 2]))
    one = Clip(30, clip.skeleton, rot, clip.skeleton.offsets[:1])
    p = joint_positions(one)[0]
    arm = p[JOINT_INDEX["left_elbow"]] - p[JOINT_INDEX["left_shoulder"]]
    assert np.allclose(arm / np.linalg.norm(arm), [0, -1, 0], atol=1e-12)


def test_resample_lengths_and_identity():
    assert resampled_length(91, 30, 10) == 31
    assert resampled_length(90, 30, 10) == 30  # 89/30 s -> floor(29.67)+1
    kp = np.random.default_rng(0).normal(size=(10, 28, 3))
    assert np.array_equal(resample_keypoints(kp, 30, 30), kp)
    assert resample_keypoints(kp, 30, 10, length=8).shape == (8, 28, 3)


def test_resample_30_10_30_consistency():
    clip = smooth_clip(91)
    down = resample_clip(clip, 10.0)
    assert down.num_frames == 31 and down.fps == 10.0
    # every 3rd frame is an original sample
    assert np.allclose(np.abs(np.sum(down.rotations * clip.rotations[::3], -1)), 1.0, atol=1e-12)
    assert np.allclose(down.root_positions, clip.root_positions[::3])
    up = resample_clip(down, 30.0, length=clip.num_frames)
    assert up.num_frames == clip.num_frames
    kp0, kp1 = keypoints(clip), keypoints(up)
    err = np.linalg.norm(kp0 - kp1, axis=-1)
    assert np.allclose(err[::3], 0, atol=1e-9)
    assert err.mean() < 0.01  # smooth motion: interpolated frames within 1 cm on average


def test_resample_rotations_slerps_between_samples():
    a = Q.identity((2,))
    b = Q.from_axis_angle(np.array([[0, 0.6, 0], [0.3, 0, 0]]))
    q = np.stack([a, -b])  # sign flip must not matter
    mid = resample_rotations(q, 1.0, 2.0)
    assert mid.shape == (3, 2, 4)
    assert np.allclose(Q.angle_between(mid[1], b), Q.angle_between(a, b) / 2, atol=1e-9)


def test_canonicalize_heading_zero_and_round_trip():
    kp = keypoints(smooth_clip(16, seed=2))
    for yaw in (0.0, 0.7, -2.5, 3.1):
        world = kp @ yaw_matrix(yaw).T + np.array([3.0, 0.0, -1.5])
        can, frame = canonicalize(world)
        assert abs(heading(can[0])) < 1e-9
        assert np.allclose(can[0, 0, [0, 2]], 0.0, atol=1e-12)  # pelvis over the origin
        assert np.allclose(can[..., 1], world[..., 1])  # height kept
        assert np.allclose(frame.to_world(frame.to_canonical(world)), world)
        assert np.isclose(np.angle(np.exp(1j * (frame.yaw - heading(kp[0]) - yaw))), 0, atol=1e-9)
    single = window_frame(kp[0])
    assert np.allclose(single.origin, window_frame(kp).origin)


def test_heading_of_rest_pose_faces_plus_z():
    kp = keypoints(Clip.rest(1))[0]
    assert abs(heading(kp)) < 1e-12
    turned = kp @ yaw_matrix(np.pi / 2).T  # facing +X
    assert np.isclose(heading(turned), np.pi / 2)


@pytest.mark.parametrize("root_relative", [True, False])
def test_normalizer_round_trip_and_range(root_relative):
    rng = np.random.default_rng(0)
    windows = rng.normal(size=(50, 16, 28, 3))
    norm = Normalizer.fit(windows, root_relative=root_relative)
    assert len(norm.lo) == (FEATURES if root_relative else 3)
    x = norm.encode(windows)
    assert x.shape == (50, 16, FEATURES) and x.dtype == np.float32
    # the data fills [-1, 1] up to the margin on each side
    edge = 1.0 / (1.0 + 2.0 * MARGIN)
    assert x.min() >= -edge - 1e-6 and x.max() <= edge + 1e-6 and x.min() < -0.9 * edge and x.max() > 0.9 * edge
    assert np.allclose(norm.decode(x), windows, atol=1e-5)
    again = Normalizer.from_dict(norm.to_dict())
    assert again == norm and again.kind == ("root_relative_minmax" if root_relative else "minmax")
    # channel layout is joint-major: keypoint j occupies channels 3j..3j+2
    one = np.zeros((28, 3))
    one[5] = [10.0, 10.0, 10.0]
    enc = norm.encode(one)
    assert np.argmax(enc) in (15, 16, 17)


def test_root_relative_features_follow_the_pelvis_and_resolve_limbs_finer():
    """Moving the whole body changes only the pelvis channels; with a root that travels metres in a
    window a hand centimetre is several times more feature units than with per-axis shared ranges."""
    rng = np.random.default_rng(1)
    windows = rng.normal(scale=0.15, size=(40, 16, 28, 3))
    windows[..., 2] += np.linspace(0.0, 8.0, 16)[:, None]            # a dash: 8 m along +z per window
    rel, shared = Normalizer.fit(windows), Normalizer.fit(windows, root_relative=False)
    moved = windows.copy()
    moved[..., :] += [0.1, 0.0, 0.2]
    d = rel.encode(moved) - rel.encode(windows)
    assert np.abs(d[..., :3]).max() > 1e-3 and np.abs(d[..., 3:]).max() < 1e-5
    hand = windows.copy()
    hand[..., 21, 2] += 0.01                                        # a centimetre forward
    gain = lambda n: np.abs(n.encode(hand) - n.encode(windows)).max()   # noqa: E731
    assert gain(rel) > 4 * gain(shared)


def test_normalizer_reads_legacy_manifests_and_rejects_unknown_kinds():
    old = Normalizer.from_dict({"lo": [-1.0, -0.1, -1.0], "hi": [1.0, 2.0, 1.0]})
    assert not old.root_relative and old.kind == "minmax"
    assert np.allclose(old.encode(np.zeros((28, 3)))[:3], [0.0, -1.0 + 0.2 / 2.1, 0.0])
    with pytest.raises(ValueError, match="unknown normaliser kind"):
        Normalizer.from_dict({"kind": "zscore", "lo": [0.0] * 3, "hi": [1.0] * 3})
    with pytest.raises(ValueError, match="3 or 84"):
        Normalizer((0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="exceed"):
        Normalizer((0.0, 0.0, 0.0), (1.0, 0.0, 1.0))


def test_windows_arithmetic():
    assert (WINDOW, CONTEXT, STRIDE) == (16, 2, 14)
    with pytest.raises(ValueError):
        num_windows(15)
    assert num_windows(16) == 1 and num_windows(17) == 2 and num_windows(30) == 2 and num_windows(31) == 3
    assert window_starts(44) == [0, 14, 28]
    for n in (16, 17, 29, 30, 31, 100):
        p = padded_length(n)
        assert p >= n and (p - WINDOW) % STRIDE == 0 and p - n < STRIDE
        starts = window_starts(n)
        assert starts[-1] + WINDOW == p
        # consecutive windows overlap by exactly CONTEXT frames
        assert all(b - a == WINDOW - CONTEXT for a, b in zip(starts, starts[1:]))
    seq = np.arange(20)[:, None] * np.ones((1, 3))
    padded = pad_to_windows(seq)
    assert padded.shape[0] == padded_length(20) == 30
    assert np.array_equal(padded[:20], seq) and np.all(padded[20:] == seq[-1])
    pi = progress_indicators(4)
    assert np.allclose(pi, [0, 0.3, 0.6, 0.9]) and progress_indicators(1).tolist() == [0.0]
