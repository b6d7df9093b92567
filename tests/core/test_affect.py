"""Affect without a model: the choices and their parts, the word rule (the shipped data file), the hold while
sampling on batched arrays (through the real sampler), and the fit's held joints."""
from __future__ import annotations

import json

import numpy as np
import pytest

from motionrefit_addon.core import affect as A
from motionrefit_addon.core.errors import SettingsError
from motionrefit_addon.core.settings import EditSettings
from motionrefit_addon.core.skeleton import EDIT_PART_JOINTS, EDIT_PARTS, NUM_JOINTS, NUM_KEYPOINTS


def test_every_joint_and_keypoint_belongs_to_exactly_one_part():
    joints = sorted(j for v in EDIT_PART_JOINTS.values() for j in v)
    keypoints = sorted(k for v in EDIT_PARTS.values() for k in v)
    assert joints == list(range(NUM_JOINTS)) and keypoints == list(range(NUM_KEYPOINTS))
    assert A.held_joints(["root"]).sum() == 1 and A.held_joints(["root"])[0]


@pytest.mark.parametrize("choice,parts", [
    ("whole_body", A.PARTS), ("left_arm", ("left_arm",)), ("right_arm", ("right_arm",)),
    ("both_arms", ("left_arm", "right_arm")), ("upper_body", ("left_arm", "right_arm", "head_torso")),
    ("legs", ("legs", "root")), ("head_torso", ("head_torso",))])
def test_explicit_choices(choice, parts):
    a = A.resolve_affect(choice, "anything at all")
    assert a.parts == parts and a.source == "choice"
    assert set(a.held) | set(a.parts) == set(A.PARTS) and not set(a.held) & set(a.parts)
    assert a.locks_anything == (choice != "whole_body")


def test_legs_and_root_go_together_and_names_are_checked():
    assert A.closed_parts(["root"]) == ("legs", "root") and A.closed_parts(["legs", "left_arm"]) == \
        ("left_arm", "legs", "root")
    with pytest.raises(ValueError, match="unknown body part"):
        A.closed_parts(["tail"])
    assert A.choice_id("Head and torso") == "head_torso" and A.choice_id("BOTH-ARMS") == "both_arms"
    assert A.choice_id("arms") is None and A.choice_id(3) is None


def test_the_setting_is_checked_stored_and_old_dicts_load():
    assert EditSettings().affect == "auto" and EditSettings(affect="Upper body").affect == "upper_body"
    with pytest.raises(SettingsError, match="affect must be one of auto, whole_body") as info:
        EditSettings(affect="tail")
    assert info.value.name == "affect"
    s = EditSettings(affect="legs", seed=2)
    assert s.as_dict()["affect"] == "legs" and EditSettings.from_dict(s.as_dict()) == s
    old = {k: v for k, v in EditSettings().as_dict().items() if k != "affect"}   # stored before the lock
    assert EditSettings.from_dict(old).affect == "whole_body"


@pytest.mark.parametrize("instruction,parts", [
    ("wave with the right hand", ("right_arm",)),
    ("raise the left arm higher", ("left_arm",)),
    ("hold both hands up high, please", ("left_arm", "right_arm")),
    ("greet someone with a wave", ("left_arm", "right_arm")),
    ("have the character keep giving a left-handed wave", ("left_arm",)),
    ("lift the chin considerably", ("head_torso",)),
    ("sink noticeably lower into the knees", ("legs", "root")),
    ("only the bottom half of the body: strolling along", ("legs", "root")),
    ("give the body above the waist a worn-out feel", ("left_arm", "right_arm", "head_torso")),
    ("walk like an old man", A.PARTS),                      # a style: nothing is locked
    ("now perform it as if drained of energy", A.PARTS),
    ("do something nice", A.PARTS),                         # no body-part word: nothing is locked
    ("WAVE   with the Right-Hand", ("right_arm",)),
    ("the harmonic feel", A.PARTS),                         # whole words: "arm" is not in "harmonic"
])
def test_the_shipped_word_rule(instruction, parts):
    a = A.resolve_affect("auto", instruction)
    assert a.source == "word_rule" and a.parts == parts, a.reason
    assert a.reason


def test_the_word_rule_is_data(tmp_path):
    path = tmp_path / "words.json"
    path.write_text(json.dumps({"version": 1, "scopes": [], "whole_body": ["sway"],
                                "parts": [{"words": ["tail"], "parts": ["root"]}]}))
    rule = A.WordRule(path)
    assert rule("wag the tail") == (("legs", "root"), "words: tail")
    assert rule("sway the tail")[0] == A.PARTS
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not a valid Affect word rule"):
        A.WordRule(path)
    assert A.describe_parts(["right_arm"]) == "right arm" and A.describe_parts(A.PARTS) == "whole body"
    assert A.describe_parts(["root", "left_arm"]) == "left arm, legs and root"
    assert A.describe_parts(["left_arm", "right_arm", "head_torso"]) == "upper body"
    assert A.describe_parts(["right_arm", "head_torso"]) == "right arm, head and torso"


class _Head:
    """A part head session stand-in with the onnxruntime interface (inputs/outputs/run), columns reordered."""
    order = ["root", "legs", "left_arm", "right_arm", "head_torso"]

    class _Io:
        def __init__(self, name):
            self.name = name

    def get_inputs(self):
        return [self._Io("text")]

    def get_outputs(self):
        return [self._Io("parts")]

    def __init__(self, **p):
        self.p = {"root": 0.1, "legs": 0.2, "left_arm": 0.9, "right_arm": 0.4, "head_torso": 0.7, **p}

    def run(self, names, feeds):
        return [np.tile([self.p[n] for n in self.order], (len(feeds["text"]), 1))]


def test_part_head_columns_follow_the_manifest_order():
    head = A.PartHead(_Head(), _Head.order)
    a = A.resolve_affect("auto", "raise the left arm", embedding=np.zeros(384, np.float32), part_head=head)
    assert A.resolve_affect("auto", "raise the left arm").parts == ("left_arm",)     # the rule alone
    assert a.source == "part_head+word_rule" and a.parts == ("left_arm", "head_torso")  # + what the head frees
    assert a.probabilities["right_arm"] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="not a permutation"):
        A.PartHead(_Head(), ["root", "legs"])


def test_auto_frees_what_either_the_part_head_or_the_word_rule_frees():
    """The head (here: left arm and head/torso only) cannot lock what the word rule frees: a style
    instruction with no body-part word stays whole-body, a leg word frees the legs and the root."""
    head = A.PartHead(_Head(), _Head.order)
    emb = np.zeros(384, np.float32)
    assert A.resolve_affect("auto", "walk like an old man", embedding=emb, part_head=head).parts == A.PARTS
    kick = A.resolve_affect("auto", "kick with the right leg", embedding=emb, part_head=head)
    assert {"legs", "root", "left_arm", "head_torso"} <= set(kick.parts)
    assert not kick.locks_anything or kick.held == ("right_arm",)



def test_a_named_half_of_the_body_is_exactly_that_half():
    """"Below the waist" / "upper body" edits exactly that half: the part head (here: left arm and head/torso)
    does not widen it, though it still widens an instruction that names no half."""
    head = A.PartHead(_Head(), _Head.order)
    emb = np.zeros(384, np.float32)
    below = A.resolve_affect("auto", "restyle just the body below the waist so it seems tired", embedding=emb,
                             part_head=head)
    assert below.parts == ("legs", "root") and below.source == "part_head+word_rule"
    assert "exactly that half" in below.reason and below.probabilities["left_arm"] == pytest.approx(0.9)
    upper = A.resolve_affect("auto", "make the upper body sad", embedding=emb, part_head=head)
    assert set(upper.parts) == {"left_arm", "right_arm", "head_torso"}
    assert A.default_word_rule().scope("wave with the right hand") is None
    assert A.resolve_affect("auto", "kick with the right leg", embedding=emb, part_head=head).parts != ("legs", "root")


def test_the_part_head_widens_the_word_rule_from_its_own_threshold():
    """Beyond the parts the words free, the head frees a part from WIDEN_THRESHOLD (0.65), not from 0.5: legs at
    0.6 under "wave with the right hand" stay held, at 0.8 they are freed (with the root)."""
    emb = np.zeros(384, np.float32)
    assert A.PART_THRESHOLD < 0.6 < A.WIDEN_THRESHOLD < 0.8
    low = A.resolve_affect("auto", "wave with the right hand", embedding=emb,
                           part_head=A.PartHead(_Head(legs=0.6, head_torso=0.1, left_arm=0.1), _Head.order))
    assert low.parts == ("right_arm",) and low.probabilities["legs"] == pytest.approx(0.6)
    high = A.resolve_affect("auto", "wave with the right hand", embedding=emb,
                            part_head=A.PartHead(_Head(legs=0.8, head_torso=0.1, left_arm=0.1), _Head.order))
    assert set(high.parts) == {"right_arm", "legs", "root"}


def _sampler_parts():
    from motionrefit_addon.core.diffusion import NoiseSchedule
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.weights import DEFAULT_FOLDER

    const = json.loads((DEFAULT_FOLDER / "manifest.json").read_text())["constants"]
    diffusion = dict(const["diffusion"])
    diffusion.pop("prediction", None)
    return Normalizer.from_dict(const["normalizer"]), NoiseSchedule.from_dict(diffusion)


@pytest.mark.parametrize("prediction", ["x0", "eps"])
def test_the_hold_keeps_the_source_through_the_real_sampler_on_several_windows(prediction):
    """A "network" that returns noise for every row of any batch: through the add-on's sampler over three
    windows, the held parts (here everything but the right arm: root and legs held, so every window's frame is
    the source's) come back as the source; the right arm does not."""
    from motionrefit_addon.core.clip import Clip
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.core.resample import resample_keypoints
    from motionrefit_addon.core.sampler import edit_keypoints
    from motionrefit_addon.core.schedulers import DDIMScheduler
    from motionrefit_addon.demo import walk_clip

    normalizer, schedule = _sampler_parts()
    clip = walk_clip(4.0, 30.0)
    src = resample_keypoints(keypoints(clip), 30.0, 10.0, length=41)
    calls = []

    def noisy(x_t, original, t, text, progress):
        calls.append(x_t.shape)
        return np.random.default_rng(len(calls)).uniform(-0.9, 0.9, np.shape(x_t)).astype(np.float32)

    keep = A.held_keypoints(A.resolve_affect("right_arm", "").held)
    fn = A.hold_denoise_fn(noisy, keep, schedule, prediction)
    batch = fn(np.zeros((3, 2, 16, 84), np.float32), np.full((3, 2, 16, 84), 0.25, np.float32),
               np.full((3, 2), 10.0, np.float32), np.zeros((3, 2, 384), np.float32), np.zeros((3, 2), np.float32))
    assert batch.shape == (3, 2, 16, 84)                                # a leading batch of seeds works as well
    if prediction == "x0":
        assert np.all(batch[..., np.repeat(keep, 3)] == 0.25) and not np.all(batch[..., ~np.repeat(keep, 3)] == 0.25)
    out = edit_keypoints(src, np.zeros(384, np.float32), fn, None, normalizer, EditSettings(seed=1, steps=4),
                         scheduler=DDIMScheduler(schedule), prediction=prediction)
    np.testing.assert_allclose(out[:, keep], src[:, keep], atol=2e-3)
    free = list(EDIT_PARTS["right_arm"])
    assert np.abs(out[2:, free] - src[2:, free]).max() > 0.05


def test_the_coordinator_never_moves_held_channels():
    keep = A.held_keypoints(["legs", "root"])
    fn = A.hold_coordinator_grad_fn(lambda x, t: (np.ones(len(x)), np.ones_like(x)), keep)
    score, grad = fn(np.zeros((2, 16, 84), np.float32), np.zeros(2, np.float32))
    assert np.all(grad[..., np.repeat(keep, 3)] == 0) and np.all(grad[..., ~np.repeat(keep, 3)] == 1)


def test_the_fit_keeps_held_joints_and_solves_the_rest_below_them():
    """Keypoints of another pose: the held joints keep the reference's own quaternions (bit for bit), the held
    pelvis its root positions, and the free arm's bones still point along the target's."""
    from motionrefit_addon.core import quaternion as Q
    from motionrefit_addon.core.fit import fit_rotations
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.demo import walk_clip

    ref = walk_clip(1.0, 24.0)
    other = walk_clip(1.0, 24.0, period=0.7, seed=3)
    rot = np.array(other.rotations)
    rot[:, 17] = Q.multiply(Q.from_axis_angle(np.array([0.0, 0.0, 1.2])), rot[:, 17])  # the right arm up
    target = keypoints(other.with_(rotations=rot))
    hold = A.held_joints(A.resolve_affect("right_arm", "").held)
    fitted = fit_rotations(target, ref.skeleton, reference=ref, fps=ref.fps, hold_joints=hold)
    sign = np.sign(np.sum(fitted.rotations[:, hold] * ref.rotations[:, hold], -1, keepdims=True))
    np.testing.assert_array_equal(sign * fitted.rotations[:, hold], ref.rotations[:, hold])
    np.testing.assert_array_equal(fitted.root_positions, ref.root_positions)
    kp = keypoints(fitted)
    np.testing.assert_allclose(kp[:, list(EDIT_PARTS["legs"])], keypoints(ref)[:, list(EDIT_PARTS["legs"])], atol=1e-12)
    # the free arm's bones (upper arm, forearm) point where the target's do, on the reference's torso
    from motionrefit_addon.core.fit import bone_direction_errors
    elbow, wrist = EDIT_PARTS["right_arm"][2:4]
    assert bone_direction_errors(kp, target)[:, [elbow - 1, wrist - 1]].max() < 1.0
    with pytest.raises(ValueError, match="needs the reference clip"):
        fit_rotations(target, ref.skeleton, hold_joints=hold)
