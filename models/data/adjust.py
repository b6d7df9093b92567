"""Procedural fine-grained adjustments of real motion windows, with exact instructions.

Every adjustment acts on model-rate windows of local body rotations ``rot (m, W, 22, 4)`` wxyz and
pelvis positions ``root (m, W, 3)`` (metres, Y-up), with a per-sample ``amount`` in
``small``/``medium``/``large`` that sets its strength, and returns new arrays. Rotations are
changed in the joints' parent frames (pre-multiplied deltas) or by scaling angles, so the
motion stays the clip's own apart from what the instruction names. Leg edits set ``ground_fix``:
after FK the sampler moves each frame vertically so the lowest foot keypoint keeps its height.

Speed and stride edits need the clip beyond the window; they are built by the sampler
(``time_scale`` below gives the source frame times).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.fk import forward_kinematics_arrays
from motionrefit_addon.core.skeleton import JOINT_INDEX, Skeleton

J = JOINT_INDEX
AMOUNTS = ("small", "medium", "large")


@dataclass(frozen=True)
class Adjustment:
    """One adjustment kind: ``name`` (key in instructions.json ``adjust``), ``strengths`` per amount,
    whether it needs a side (left/right), is locomotion-only, changes time, or needs a ground fix."""

    name: str
    strengths: tuple[float, float, float]
    sided: bool = False
    applies_to: str = "all"  # "all", "locomotion" or "arm_gesture" (contents where the edit is visible)
    time_warp: bool = False
    ground_fix: bool = False
    exclude_contents: tuple[str, ...] = ()  # e.g. no "faster" for runs and dashes (beyond the natural range)

    def applies(self, content: str) -> bool:
        if content in self.exclude_contents:
            return False
        return self.applies_to == "all" or content in CONTENT_GROUPS[self.applies_to]


#: Content groups an adjustment can be restricted to: straightening or less swing needs bent,
#: swinging limbs (locomotion); lowering an arm needs a raised one (arm gestures).
CONTENT_GROUPS = {
    "locomotion": frozenset({"walk", "run", "dash", "walk-back", "walk-left", "walk-right",
                             "walk-turn-left", "walk-turn-right"}),
    "arm_gesture": frozenset({"wave-left-hand", "wave-right-hand", "wave-both-hands", "raise-up-left-hand",
                              "raise-up-right-hand", "raise-up-both-hands", "bye", "byebye", "guide", "respond",
                              "call", "punch", "slash"}),
}


def content_side(content: str) -> str | None:
    """The hand a content names ("left"/"right"), or ``None``."""
    for side in ("left", "right"):
        if f"{side}-hand" in content:
            return side
    return None


ADJUSTMENTS: dict[str, Adjustment] = {a.name: a for a in (
    Adjustment("raise_arm", (np.radians(12), np.radians(25), np.radians(40)), sided=True),
    Adjustment("lower_arm", (np.radians(12), np.radians(22), np.radians(35)), sided=True, applies_to="arm_gesture"),
    Adjustment("raise_arms", (np.radians(12), np.radians(25), np.radians(40))),
    Adjustment("lower_arms", (np.radians(12), np.radians(22), np.radians(35)), applies_to="arm_gesture"),
    Adjustment("bend_elbows", (np.radians(12), np.radians(25), np.radians(40))),
    Adjustment("straighten_elbows", (0.3, 0.55, 0.85)),
    Adjustment("bend_knees", (np.radians(10), np.radians(20), np.radians(32)), ground_fix=True),
    Adjustment("straighten_knees", (0.3, 0.55, 0.85), applies_to="locomotion", ground_fix=True),
    Adjustment("lean_forward", (np.radians(8), np.radians(16), np.radians(28))),
    Adjustment("lean_back", (np.radians(6), np.radians(12), np.radians(20))),
    Adjustment("head_down", (np.radians(10), np.radians(20), np.radians(35))),
    Adjustment("head_up", (np.radians(10), np.radians(18), np.radians(30))),
    Adjustment("swing_more", (1.3, 1.6, 2.0), applies_to="locomotion"),
    Adjustment("swing_less", (0.7, 0.45, 0.2), applies_to="locomotion"),
    Adjustment("faster", (1.2, 1.4, 1.7), time_warp=True, exclude_contents=("dash", "run")),
    Adjustment("slower", (0.8, 0.65, 0.5), time_warp=True),
    Adjustment("bigger_steps", (1.15, 1.3, 1.5), applies_to="locomotion", ground_fix=True, exclude_contents=("dash", "run")),
    Adjustment("smaller_steps", (0.85, 0.7, 0.5), applies_to="locomotion", ground_fix=True),
)}

_X = np.array([1.0, 0.0, 0.0])


def _premultiply(rot: np.ndarray, joint: int, delta: np.ndarray) -> None:
    """``rot[..., joint] = delta * rot[..., joint]`` in place (delta in the parent frame)."""
    rot[..., joint, :] = Q.multiply(delta, rot[..., joint, :])


def _about_x(angle: np.ndarray) -> np.ndarray:
    """``(m,)`` angles -> ``(m, 1, 4)`` quaternions about the parent's X axis (the body's lateral axis)."""
    return Q.from_axis_angle(np.asarray(angle)[:, None, None] * _X)


def arm_elevation_delta(skeleton: Skeleton, rot: np.ndarray, root: np.ndarray, side: str,
                        angle: np.ndarray) -> np.ndarray:
    """Raise (``angle > 0``) or lower (``< 0``) the upper arm(s) of ``side`` by ``angle (m,)`` radians
    in the vertical plane through the arm, clamped to keep it between 5 and 165 degrees from hanging
    straight down. Returns new rotations."""
    out = rot.copy()
    m, w = rot.shape[:2]
    _, glob = forward_kinematics_arrays(skeleton, rot.reshape(m * w, -1, 4), root.reshape(m * w, 3), joints=15)
    glob = glob.reshape(m, w, 15, 3, 3)
    for s in (("left", "right") if side == "both" else (side,)):
        sh, el, col = J[f"{s}_shoulder"], J[f"{s}_elbow"], J[f"{s}_collar"]
        down = np.einsum("mwji,j->mwi", glob[:, :, col], np.array([0.0, -1.0, 0.0]))  # world down in collar frame
        d = Q.rotate(rot[:, :, sh], skeleton.offsets[el])
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        elevation = np.arccos(np.clip((d * down).sum(-1), -1.0, 1.0))  # (m, w)
        axis = np.cross(down, d)
        norm = np.linalg.norm(axis, axis=-1, keepdims=True)
        fallback = np.array([0.0, 0.0, 1.0 if s == "left" else -1.0])  # arm straight down: raise sideways
        axis = np.where(norm > 1e-6, axis / np.maximum(norm, 1e-12), fallback)
        a = np.broadcast_to(np.asarray(angle)[:, None], elevation.shape)
        a = np.clip(a, np.radians(5.0) - elevation, np.radians(165.0) - elevation)
        a = np.where((a > 0) == (np.asarray(angle)[:, None] > 0), a, 0.0)  # never reverse the instruction
        _premultiply(out, sh, Q.from_axis_angle(axis * a[..., None]))
    return out


def _scale_bend(rot: np.ndarray, joints: list[int], add: np.ndarray | None = None,
                factor: np.ndarray | None = None, limit: float = np.radians(150)) -> np.ndarray:
    """Bend joints more (``add`` radians ``(m,)`` along each frame's own bend axis) or less
    (angle times ``factor (m,)``). A frame whose joint is straight uses the window's mean axis."""
    out = rot.copy()
    for j in joints:
        aa = Q.to_axis_angle(rot[:, :, j])  # (m, w, 3)
        ang = np.linalg.norm(aa, axis=-1, keepdims=True)
        axis = aa / np.maximum(ang, 1e-9)
        mean_axis = aa.sum(1, keepdims=True)
        mean_axis = mean_axis / np.maximum(np.linalg.norm(mean_axis, axis=-1, keepdims=True), 1e-9)
        axis = np.where(ang > np.radians(3), axis, mean_axis)
        if add is not None:
            new = np.minimum(ang + np.asarray(add)[:, None, None], limit)
            new = np.maximum(new, ang)
        else:
            new = ang * np.asarray(factor)[:, None, None]
        out[:, :, j] = Q.from_axis_angle(axis * new)
    return out


def _scale_about_mean(rot: np.ndarray, joints: list[int], factor: np.ndarray) -> np.ndarray:
    """Scale each joint's deviation from its window-mean rotation by ``factor (m,)``."""
    out = rot.copy()
    for j in joints:
        q = Q.make_continuous(rot[:, :, j], axis=1)
        mean = Q.normalize(q.mean(axis=1, keepdims=True))
        dev = Q.multiply(Q.conjugate(mean), q)
        aa = Q.to_axis_angle(dev) * np.asarray(factor)[:, None, None]
        out[:, :, j] = Q.multiply(mean, Q.from_axis_angle(aa))
    return out


def apply(name: str, skeleton: Skeleton, rot: np.ndarray, root: np.ndarray, strength: np.ndarray,
          side: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Apply adjustment ``name`` with per-sample ``strength (m,)`` (from ``ADJUSTMENTS[name].strengths``).

    ``rot (m, W, 22, 4)``, ``root (m, W, 3)`` float64 -> new ``(rot, root)``. Time-warp adjustments
    (faster/slower) are not handled here (see :func:`time_scale`)."""
    rot = np.asarray(rot, dtype=np.float64)
    root = np.asarray(root, dtype=np.float64)
    s = np.asarray(strength, dtype=np.float64)
    if name == "raise_arm":
        return arm_elevation_delta(skeleton, rot, root, side, s), root
    if name == "lower_arm":
        return arm_elevation_delta(skeleton, rot, root, side, -s), root
    if name == "raise_arms":
        return arm_elevation_delta(skeleton, rot, root, "both", s), root
    if name == "lower_arms":
        return arm_elevation_delta(skeleton, rot, root, "both", -s), root
    if name == "bend_elbows":
        return _scale_bend(rot, [J["left_elbow"], J["right_elbow"]], add=s), root
    if name == "straighten_elbows":
        return _scale_bend(rot, [J["left_elbow"], J["right_elbow"]], factor=1.0 - s), root
    if name == "bend_knees":
        return _scale_bend(rot, [J["left_knee"], J["right_knee"]], add=s), root
    if name == "straighten_knees":
        return _scale_bend(rot, [J["left_knee"], J["right_knee"]], factor=1.0 - s), root
    if name in ("lean_forward", "lean_back"):
        out = rot.copy()
        delta = _about_x((s if name == "lean_forward" else -s) / 3.0)
        for j in (J["spine1"], J["spine2"], J["spine3"]):
            _premultiply(out, j, delta)
        return out, root
    if name in ("head_down", "head_up"):
        out = rot.copy()
        delta = _about_x((s if name == "head_down" else -s) / 2.0)
        for j in (J["neck"], J["head"]):
            _premultiply(out, j, delta)
        return out, root
    if name in ("swing_more", "swing_less"):
        joints = [J["left_shoulder"], J["right_shoulder"], J["left_elbow"], J["right_elbow"]]
        return _scale_about_mean(rot, joints, s), root
    if name in ("bigger_steps", "smaller_steps"):
        joints = [J["left_hip"], J["right_hip"], J["left_knee"], J["right_knee"]]
        out = _scale_about_mean(rot, joints, s)
        new_root = root.copy()
        horizontal = root[:, :, [0, 2]] - root[:, :1, [0, 2]]
        new_root[:, :, [0, 2]] = root[:, :1, [0, 2]] + horizontal * s[:, None, None]
        return out, new_root
    raise ValueError(f"unknown adjustment {name!r} (known: {sorted(ADJUSTMENTS)})")


def time_scale(start: np.ndarray, speed: np.ndarray, window: int) -> np.ndarray:
    """Fractional source frames ``(m, window)`` of a window played ``speed`` times as fast from ``start``."""
    return np.asarray(start, dtype=np.float64)[:, None] + np.asarray(speed)[:, None] * np.arange(window)
