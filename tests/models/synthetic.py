"""Procedural test data in the format of ``models.data`` samplers (tests only, never shipped).

Motions are a parametric gait on the neutral skeleton run through the real FK: legs swing at a stride
frequency, arms swing in anti-phase with the legs (a "natural" motion), the root walks forward and turns.
Instructions modify one parameter ("raise the left arm", "walk faster", ...), so the edited window is a
deterministic function of the original window and the text, which a denoiser can learn in seconds.
Composited windows (for the coordinator) break the arm/leg phase lock, as cut-and-mixed body parts do.
"""
from __future__ import annotations

import numpy as np

from motionrefit_addon.core.canonical import canonicalize
from motionrefit_addon.core.fk import forward_kinematics_arrays
from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.skeleton import JOINT_INDEX, KEYPOINT_JOINTS, neutral_skeleton

FPS = 10.0
INSTRUCTIONS = ("raise the left arm", "walk faster", "swing the arms more", "crouch while walking")
_SKEL = neutral_skeleton()
_J = JOINT_INDEX


def _random_params(rng: np.random.Generator) -> dict:
    return dict(freq=rng.uniform(0.7, 1.1), speed=rng.uniform(0.3, 1.0), leg=rng.uniform(0.25, 0.5),
                arm=rng.uniform(0.15, 0.4), arm_phase=np.pi, raise_left=0.0, crouch=0.0,
                turn=rng.uniform(-0.3, 0.3), phase=rng.uniform(0, 2 * np.pi), heading=rng.uniform(-np.pi, np.pi),
                x=rng.uniform(-2, 2), z=rng.uniform(-2, 2))


def _edit(params: dict, instruction: str) -> dict:
    p = dict(params)
    if instruction == "raise the left arm":
        p["raise_left"] = 1.3
    elif instruction == "walk faster":
        p["freq"] *= 1.5
        p["speed"] *= 1.6
    elif instruction == "swing the arms more":
        p["arm"] = 0.9
    elif instruction == "crouch while walking":
        p["crouch"] = 0.6
    else:
        raise ValueError(instruction)
    return p


def motion_keypoints(params: dict, num_frames: int = 16, start: float = 0.0) -> np.ndarray:
    """World keypoints ``(num_frames, 28, 3)`` of the parametric gait from time ``start`` seconds."""
    t = start + np.arange(num_frames) / FPS
    w = 2 * np.pi * params["freq"] * t + params["phase"]
    aa = np.zeros((num_frames, 55, 3))
    yaw = params["heading"] + params["turn"] * t
    aa[:, 0, 1] = yaw
    aa[:, _J["left_hip"], 0] = params["leg"] * np.sin(w) - params["crouch"]
    aa[:, _J["right_hip"], 0] = -params["leg"] * np.sin(w) - params["crouch"]
    aa[:, _J["left_knee"], 0] = 0.3 * np.maximum(0, np.sin(w + 1.0)) + 2 * params["crouch"]
    aa[:, _J["right_knee"], 0] = 0.3 * np.maximum(0, -np.sin(w + 1.0)) + 2 * params["crouch"]
    arm = params["arm"] * np.sin(w + params["arm_phase"])
    aa[:, _J["left_shoulder"], 2] = -1.2 + params["raise_left"]
    aa[:, _J["right_shoulder"], 2] = 1.2
    aa[:, _J["left_elbow"], 1] = arm
    aa[:, _J["right_elbow"], 1] = arm
    aa[:, _J["left_shoulder"], 0] = -arm
    aa[:, _J["right_shoulder"], 0] = arm
    rot = Q.from_axis_angle(aa)
    dist = params["speed"] * t
    root = np.stack([params["x"] + np.sin(yaw) * dist, 0.95 - 0.25 * params["crouch"] + 0 * t,
                     params["z"] + np.cos(yaw) * dist], axis=-1)
    pos, _ = forward_kinematics_arrays(_SKEL, rot, root, joints=max(KEYPOINT_JOINTS) + 1)
    return pos[:, list(KEYPOINT_JOINTS)]


class SyntheticTripletSampler:
    """``sample(n, rng)`` -> the ``models.data.TripletSampler`` dict format."""

    def __init__(self, fixed_pairs_only: bool = False):
        self.fixed_pairs_only = fixed_pairs_only

    def sample(self, n: int, rng: np.random.Generator) -> dict:
        edited, original, text, progress = [], [], [], []
        for _ in range(n):
            p = _random_params(rng)
            instr = INSTRUCTIONS[rng.integers(len(INSTRUCTIONS))]
            original.append(canonicalize(motion_keypoints(p))[0])
            edited.append(canonicalize(motion_keypoints(_edit(p, instr)))[0])
            text.append(instr)
            progress.append(rng.uniform(0, 0.9))
        return dict(edited=np.stack(edited), original=np.stack(original), instruction=text,
                    progress=np.array(progress), kind=["synthetic"] * n)


class SyntheticCoordinatorSampler:
    """``sample(n, rng)`` -> the ``models.data.CoordinatorSampler`` dict format (half natural)."""

    def sample(self, n: int, rng: np.random.Generator) -> dict:
        windows, labels = [], []
        for i in range(n):
            p = _random_params(rng)
            natural = i % 2 == 0
            if not natural:
                p["arm_phase"] = rng.uniform(-0.5 * np.pi, 0.5 * np.pi)   # arms out of step with the legs
                p["arm"] = max(p["arm"], 0.3)
            windows.append(canonicalize(motion_keypoints(p))[0])
            labels.append(1 if natural else 0)
        return dict(window=np.stack(windows), label=np.array(labels))


def synthetic_sequence(num_frames: int, seed: int = 0) -> np.ndarray:
    """A world-space gait ``(num_frames, 28, 3)`` at 10 fps for sampler tests."""
    return motion_keypoints(_random_params(np.random.default_rng(seed)), num_frames)
