"""Body-part masks per content (``annotations/masks.json``) and the motion-energy check.

A mask is a pair of SMPL-X joint sets: ``hard`` (take the target's rotation in BLD) and ``soft``
(slerped with alpha), plus the name of the body ``part`` it stands for (used in instructions).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_BODY_JOINTS

from .blend import joint_mask

ANNOTATIONS = Path(__file__).resolve().parent / "annotations"


@dataclass(frozen=True)
class BodyMask:
    """``part`` name, ``hard``/``soft`` ``(22,)`` bool masks over the body joints."""

    part: str
    hard: np.ndarray
    soft: np.ndarray

    @property
    def hard_names(self) -> list[str]:
        return [JOINT_NAMES[j] for j in np.flatnonzero(self.hard)]

    @property
    def soft_names(self) -> list[str]:
        return [JOINT_NAMES[j] for j in np.flatnonzero(self.soft)]


def _mask(part: str, entry: dict) -> BodyMask:
    for name in entry["hard"] + entry["soft"]:
        if name not in JOINT_INDEX or JOINT_INDEX[name] >= NUM_BODY_JOINTS:
            raise ValueError(f"masks.json: {name!r} in part {part!r} is not an SMPL-X body joint")
    hard, soft = joint_mask(entry["hard"], NUM_BODY_JOINTS), joint_mask(entry["soft"], NUM_BODY_JOINTS)
    if np.any(hard & soft):
        raise ValueError(f"masks.json: part {part!r} has joints both hard and soft")
    if soft[0]:
        raise ValueError(f"masks.json: part {part!r} makes the pelvis soft (it must be hard or absent)")
    return BodyMask(part, hard, soft)


@dataclass(frozen=True)
class MaskTable:
    """``parts``: generic masks by part name; ``contents``: the mask of each annotated content."""

    parts: dict[str, BodyMask]
    contents: dict[str, BodyMask]

    @classmethod
    def load(cls, path: Path | None = None) -> "MaskTable":
        data = json.loads(Path(path or ANNOTATIONS / "masks.json").read_text())
        parts = {p: _mask(p, e) for p, e in data["parts"].items()}
        contents = {c: _mask(e["part"], e) for c, e in data["contents"].items()}
        return cls(parts, contents)

    def for_content(self, content: str) -> BodyMask | None:
        return self.contents.get(content)


# --------------------------------------------------------------------------------------
# Motion-energy check
# --------------------------------------------------------------------------------------
def joint_energy(rotations: np.ndarray, fps: float) -> np.ndarray:
    """Mean angular speed (rad/s) of each joint's local rotation, ``(F, J, 4)`` -> ``(J,)``.

    Joint 0 (the global orientation) is included; callers usually ignore it."""
    q = np.asarray(rotations, dtype=np.float64)
    return Q.angle_between(q[:-1], q[1:]).mean(axis=0) * fps


@dataclass(frozen=True)
class MaskCheck:
    clip_id: str
    content: str
    part: str
    top_joints: list[str]           # the 3 most moving joints (excluding the pelvis)
    in_mask_share: float            # share of the energy inside hard+soft
    expected_share: float           # share of the joints inside hard+soft (uniform motion)
    flagged: bool
    reason: str


def check_clip(clip_id: str, content: str, mask: BodyMask, rotations: np.ndarray, fps: float) -> MaskCheck:
    """Flag a clip whose most moving joint lies outside its mask, or whose mask holds less than
    its uniform share of the motion energy."""
    e = joint_energy(rotations[:, :NUM_BODY_JOINTS], fps)[1:]  # drop the pelvis orientation
    names = JOINT_NAMES[1:NUM_BODY_JOINTS]
    inside = (mask.hard | mask.soft)[1:]
    order = np.argsort(-e)
    top = [names[j] for j in order[:3]]
    share = float(e[inside].sum() / max(e.sum(), 1e-12))
    expected = float(inside.mean())
    reasons = []
    if not inside[order[0]]:
        reasons.append(f"most moving joint {names[order[0]]} is outside the {mask.part} mask")
    if share < expected:
        reasons.append(f"mask holds {share:.0%} of the motion, less than its {expected:.0%} of the joints")
    return MaskCheck(clip_id, content, mask.part, top, share, expected, bool(reasons), "; ".join(reasons))
