"""Issue 11's measures on constructed motions (the neutral skeleton's rest pose, moved by hand)."""
import numpy as np
import pytest

from models.eval import measures as X
from motionrefit_addon.core.canonical import yaw_matrix
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fk import keypoints
from motionrefit_addon.core.skeleton import KEYPOINT_NAMES

K = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
FPS = 10.0


@pytest.fixture(scope="module")
def rest():
    """``(28, 3)`` rest keypoints standing at the origin (T-pose, facing +Z, left = +X)."""
    kp = keypoints(Clip.rest(1))[0]
    return kp - np.array([kp[0, 0], 0.0, kp[0, 2]])


def walk(rest, frames=60, speed=1.2, turn_deg_per_s=0.0):
    """A rigid body gliding forward at ``speed`` m/s (and turning), ``(F, 28, 3)``."""
    out, pos, yaw = [], np.zeros(3), 0.0
    for f in range(frames):
        out.append(rest @ yaw_matrix(yaw).T + pos)
        pos = pos + yaw_matrix(yaw) @ np.array([0.0, 0.0, speed / FPS])
        yaw += np.radians(turn_deg_per_s) / FPS
    return np.stack(out)


def test_root_and_pose_split_the_distance(rest):
    a = walk(rest, 20)
    shifted = a + np.array([0.3, 0.0, 0.4])
    np.testing.assert_allclose(X.root_cm(shifted, a), 50.0)
    np.testing.assert_allclose(X.pose_cm(shifted, a), 0.0, atol=1e-9)
    bent = a.copy()
    bent[:, K["left_wrist"], 1] += 0.27
    np.testing.assert_allclose(X.root_cm(bent, a), 0.0)
    np.testing.assert_allclose(X.pose_cm(bent, a), 1.0)            # 27 cm on one of 27 keypoints
    np.testing.assert_allclose(X.keypoint_cm(bent, a), 27.0 / 28)
    batch = np.stack([a, shifted, bent])
    np.testing.assert_allclose(X.root_cm(batch, a[None]), [0.0, 50.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(X.keeps_root(np.stack([a, a, a]), batch), [True, False, True])


def test_legs_and_end_distance_see_a_changed_pace_not_an_arm(rest):
    src = walk(rest, 40, speed=1.0)
    fast = walk(rest, 40, speed=1.5)
    arm = src.copy()
    arm[:, K["right_wrist"]] += [0.0, 0.5, 0.0]
    assert X.legs_moved_cm(arm, src) == pytest.approx(0.0)
    # 0.5 m/s faster: the legs are 5 cm/frame further ahead, 97.5 cm on average over 40 frames
    assert X.legs_moved_cm(fast, src) == pytest.approx(100 * 0.05 * np.arange(40).mean())
    assert X.end_distance_m(src) == pytest.approx(3.9)
    assert X.end_distance_m(fast) / X.end_distance_m(src) == pytest.approx(1.5)


def waving(rest, freq, amp, frames=70, raised=True, axis=0, turn_deg_per_s=20.0):
    """A turning walk with the right wrist raised above the shoulder, swinging ``amp`` m along the body's
    ``axis`` (0: side to side, 2: forward/back) at ``freq`` Hz."""
    kp = walk(rest, frames, speed=1.0, turn_deg_per_s=turn_deg_per_s)
    yaw = np.radians(turn_deg_per_s) / FPS * np.arange(frames)
    w, s = K["right_wrist"], K["right_shoulder"]
    t = np.arange(frames) / FPS
    local = np.zeros((frames, 3))
    local[:, 1] = 0.45 if raised else -0.5
    local[:, axis] += amp * np.sin(2 * np.pi * freq * t)
    kp[:, w] = kp[:, s] + np.einsum("fij,fj->fi", yaw_matrix(yaw), local)
    return kp


def test_wrist_swing_reads_a_wave_on_a_turning_walk(rest):
    got = X.wrist_swing(waving(rest, 1.6, 0.08), "right", FPS)
    assert got["raised"] and got["seconds"] == pytest.approx(7.0)
    assert got["frequency_hz"] == pytest.approx(1.6, abs=0.05)
    assert got["amplitude_cm"] == pytest.approx(8.0, rel=0.1)
    slow = X.wrist_swing(waving(rest, 0.85, 0.05), "right", FPS, wave_band=(1.12, 2.08))
    assert slow["frequency_hz"] == pytest.approx(0.85, abs=0.05)
    assert slow["amplitude_cm"] == pytest.approx(5.0, rel=0.1)
    assert slow["wave_band_cm"] < 0.5            # a slow sway is no swing at a wave's frequency
    assert X.wrist_swing(waving(rest, 1.6, 0.08), "right", FPS, wave_band=(1.12, 2.08))["wave_band_cm"] == \
        pytest.approx(8.0, rel=0.1)
    assert "wave_band_cm" not in got
    # a forward/back swing is not side to side; the other wrist does not wave; a lowered arm is not raised
    assert X.wrist_swing(waving(rest, 1.6, 0.08, axis=2), "right", FPS)["amplitude_cm"] < 1.0
    assert X.wrist_swing(waving(rest, 1.6, 0.08), "left", FPS)["amplitude_cm"] < 1.0
    assert not X.wrist_swing(waving(rest, 1.6, 0.08, raised=False), "right", FPS)["raised"]
    with pytest.raises(ValueError, match="side"):
        X.wrist_swing(waving(rest, 1.6, 0.08), "middle", FPS)


def test_named_side():
    assert X.named_side("wave with the right hand") == "right"
    assert X.named_side("Left arm up, then the left arm down") == "left"
    assert X.named_side("raise the left arm while turning right") is None
    assert X.named_side("bow deeply") is None
    assert X.named_side("leftover rightness") is None


def test_side_correct_names_the_arm_that_changes(rest):
    src = walk(rest, 20)
    left_up = src.copy()
    left_up[:, K["left_wrist"], 1] += 0.3
    left_up[:, K["right_wrist"], 1] += 0.05
    assert X.arm_change_cm(left_up, src, "left") == pytest.approx(0.3 / 4 * 100)
    np.testing.assert_array_equal(X.side_correct(np.stack([left_up, left_up]), np.stack([src, src]),
                                                 ["left", "right"]), [True, False])
    # the whole body turned by 90 degrees and moved: no arm changed
    turned = src @ yaw_matrix(np.pi / 2).T + np.array([1.0, 0.0, 0.0])
    assert X.arm_change_cm(turned, src, "left") == pytest.approx(0.0, abs=1e-9)


def test_part_accuracy_and_ratio():
    labels = np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 1]], np.float32)
    probs = np.array([[0.9, 0.2, 0.1, 0.0, 0.4], [0.6, 0.7, 0.0, 0.1, 0.8]])
    acc = X.part_accuracy(probs, labels)
    assert acc["exact"] == 50.0 and acc["mean"] == 90.0
    assert acc["left_arm"] == 50.0 and acc["right_arm"] == 100.0 and acc["root"] == 100.0
    with pytest.raises(ValueError, match="probabilities"):
        X.part_accuracy(probs * 4 - 2, labels)
    with pytest.raises(ValueError, match=r"\(n, 5\)"):
        X.part_accuracy(probs[:, :4], labels[:, :4])
    mean, ci = X.ratio_ci95([2.0, 4.0], [1.0, 2.0])
    assert mean == 2.0 and ci == 0.0
