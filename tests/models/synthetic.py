"""Procedural test data in the format of ``models.data`` samplers (tests only, never shipped).

Motions are a parametric gait on the neutral skeleton run through the real FK: legs swing at a stride
frequency, arms swing in anti-phase with the legs (a "natural" motion), the root walks forward and turns.
Instructions modify one parameter ("raise the left arm", "walk faster", ...), so the edited window is a
deterministic function of the original window and the text, which a denoiser can learn in seconds.
Composited windows (for the coordinator) take the upper body of a different gait: arms out of step with the
legs, swinging wide and held up.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from motionrefit_addon.core.canonical import canonicalize
from motionrefit_addon.core.fk import forward_kinematics_arrays
from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.skeleton import JOINT_INDEX, KEYPOINT_JOINTS, neutral_skeleton

FPS = 10.0
#: the tiny training config the model tests train with
TINY_CONFIG = Path(__file__).resolve().parents[2] / "models" / "configs" / "tiny.json"
INSTRUCTIONS = ("raise the left arm", "walk faster", "swing the arms more", "crouch while walking")
#: the parts each synthetic instruction changes, in models.networks / core.skeleton EDIT_PARTS order
#: (left_arm, right_arm, legs, head_torso, root): the part head's labels
PARTS = {"raise the left arm": (1, 0, 0, 0, 0), "walk faster": (1, 1, 1, 0, 1),
         "swing the arms more": (1, 1, 0, 0, 0), "crouch while walking": (0, 0, 1, 0, 1)}
_SKEL = neutral_skeleton()
_J = JOINT_INDEX


def _random_params(rng: np.random.Generator, n: int) -> dict:
    """Gait parameters, each an ``(n,)`` array."""
    u = lambda lo, hi: rng.uniform(lo, hi, n)  # noqa: E731
    return dict(freq=u(0.7, 1.1), speed=u(0.3, 1.0), leg=u(0.25, 0.5), arm=u(0.15, 0.4),
                arm_phase=np.full(n, np.pi), raise_left=np.zeros(n), crouch=np.zeros(n), turn=u(-0.3, 0.3),
                phase=u(0, 2 * np.pi), heading=u(-np.pi, np.pi), x=u(-2, 2), z=u(-2, 2))


def _edit(params: dict, instructions: list[str]) -> dict:
    p = {k: v.copy() for k, v in params.items()}
    which = np.array(instructions)
    sel = which == "raise the left arm"
    p["raise_left"][sel] = 1.3
    sel = which == "walk faster"
    p["freq"][sel] *= 1.5
    p["speed"][sel] *= 1.6
    p["arm"][which == "swing the arms more"] = 0.9
    p["crouch"][which == "crouch while walking"] = 0.6
    if not np.isin(which, INSTRUCTIONS).all():
        raise ValueError(f"unknown synthetic instruction in {sorted(set(which) - set(INSTRUCTIONS))}")
    return p


def motion_keypoints(params: dict, num_frames: int = 16) -> np.ndarray:
    """World keypoints ``(n, num_frames, 28, 3)`` of the parametric gaits ``params`` (arrays ``(n,)``)."""
    n = len(params["freq"])
    P = {k: np.asarray(v, dtype=np.float64)[:, None] for k, v in params.items()}   # (n, 1)
    t = np.arange(num_frames)[None, :] / FPS                                     # (1, F)
    w = 2 * np.pi * P["freq"] * t + P["phase"]
    aa = np.zeros((n, num_frames, 55, 3))
    yaw = P["heading"] + P["turn"] * t
    aa[..., 0, 1] = yaw
    aa[..., _J["left_hip"], 0] = P["leg"] * np.sin(w) - P["crouch"]
    aa[..., _J["right_hip"], 0] = -P["leg"] * np.sin(w) - P["crouch"]
    aa[..., _J["left_knee"], 0] = 0.3 * np.maximum(0, np.sin(w + 1.0)) + 2 * P["crouch"]
    aa[..., _J["right_knee"], 0] = 0.3 * np.maximum(0, -np.sin(w + 1.0)) + 2 * P["crouch"]
    arm = P["arm"] * np.sin(w + P["arm_phase"])
    aa[..., _J["left_shoulder"], 2] = -1.2 + P["raise_left"]
    aa[..., _J["right_shoulder"], 2] = 1.2
    aa[..., _J["left_elbow"], 1] = arm
    aa[..., _J["right_elbow"], 1] = arm
    aa[..., _J["left_shoulder"], 0] = -arm
    aa[..., _J["right_shoulder"], 0] = arm
    rot = Q.from_axis_angle(aa).reshape(n * num_frames, 55, 4)
    dist = P["speed"] * t
    root = np.stack([P["x"] + np.sin(yaw) * dist, 0.95 - 0.25 * P["crouch"] + 0 * t,
                     P["z"] + np.cos(yaw) * dist], axis=-1).reshape(n * num_frames, 3)
    pos, _ = forward_kinematics_arrays(_SKEL, rot, root, joints=max(KEYPOINT_JOINTS) + 1)
    return pos[:, list(KEYPOINT_JOINTS)].reshape(n, num_frames, len(KEYPOINT_JOINTS), 3)


def _canonical(windows: np.ndarray) -> np.ndarray:
    return np.stack([canonicalize(w)[0] for w in windows])


class SyntheticTripletSampler:
    """``sample(n, rng)`` -> the ``models.data.TripletSampler`` dict format."""

    def __init__(self, fixed_pairs_only: bool = False):
        self.fixed_pairs_only = fixed_pairs_only

    def sample(self, n: int, rng: np.random.Generator) -> dict:
        p = _random_params(rng, n)
        instr = [INSTRUCTIONS[i] for i in rng.integers(len(INSTRUCTIONS), size=n)]
        return dict(edited=_canonical(motion_keypoints(_edit(p, instr))),
                    original=_canonical(motion_keypoints(p)), instruction=instr,
                    progress=rng.uniform(0, 0.9, n), kind=["synthetic"] * n,
                    parts=np.array([PARTS[t] for t in instr], np.float32))


class SyntheticCoordinatorSampler:
    """``sample(n, rng)`` -> the ``models.data.CoordinatorSampler`` dict format (half natural)."""

    def sample(self, n: int, rng: np.random.Generator) -> dict:
        p = _random_params(rng, n)
        natural = np.arange(n) % 2 == 0
        composited = ~natural       # another gait's upper body: arms out of step, wide and raised
        k = int(composited.sum())
        p["arm_phase"][composited] = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, k)
        p["arm"][composited] = rng.uniform(0.5, 0.9, k)
        p["raise_left"][composited] = rng.uniform(0.4, 1.0, k)
        return dict(window=_canonical(motion_keypoints(p)), label=natural.astype(np.int64))


def synthetic_sequence(num_frames: int, seed: int = 0) -> np.ndarray:
    """A world-space gait ``(num_frames, 28, 3)`` at 10 fps for sampler tests."""
    return motion_keypoints(_random_params(np.random.default_rng(seed), 1), num_frames)[0]


def synthetic_embed(texts) -> np.ndarray:
    """The synthetic data's instruction vectors: a fixed random unit vector per instruction ``(N, 384)``
    (the synthetic vocabulary is four sentences; real training embeds with the shipped text encoder)."""
    table = {t: np.random.default_rng(1000 + i).standard_normal(384) for i, t in enumerate(INSTRUCTIONS)}
    return np.stack([table[t] / np.linalg.norm(table[t]) for t in texts]).astype(np.float32)


def synthetic_training_data():
    """``models.train.TrainingData`` over the synthetic samplers, with a normaliser fitted to them."""
    from models.train import TrainingData
    from motionrefit_addon.core.normalize import Normalizer

    batch = SyntheticTripletSampler().sample(256, np.random.default_rng(123))
    normalizer = Normalizer.fit(np.concatenate([batch["edited"], batch["original"]]))
    return TrainingData(SyntheticTripletSampler(), SyntheticTripletSampler(), SyntheticCoordinatorSampler(),
                        SyntheticCoordinatorSampler(), normalizer)


def quiet(_msg) -> None:
    """A ``log`` callback for ``models.train.train`` that prints nothing."""
