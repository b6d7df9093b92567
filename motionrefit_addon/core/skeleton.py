"""The SMPL-X kinematic tree, MotionReFit's 28 keypoints, and the project's neutral skeleton.

Only public facts are used here: the SMPL-X joint *names* and *parent indices*. No value from
SMPL-X model files (rest joint positions, shape blendshapes) is copied. The project's own
neutral skeleton (:func:`neutral_skeleton`) takes its bone lengths from the Bandai Namco
Research Motion Dataset skeleton mapped onto SMPL-X joint names (see ``NEUTRAL_OFFSETS``);
users' rigs bring their own rest pose at run time.

Conventions (the one place they are stated; see also :mod:`motionrefit_addon.core.axes`):

* model space is **Y-up, metres**, the body faces **+Z** in its rest pose and its left is **+X**
  (SMPL-X's native frame);
* every joint's rest frame is aligned with the model axes (SMPL-X convention), so a joint's
  local rotation is a rotation in its parent's axes, exactly like an SMPL-X axis-angle entry;
* ``Skeleton.offsets[j]`` is the rest offset of joint ``j`` from its parent, in metres; for the
  root (pelvis) it is the rest position of the pelvis above the floor origin.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
    "left_index1", "left_index2", "left_index3", "left_middle1", "left_middle2", "left_middle3",
    "left_pinky1", "left_pinky2", "left_pinky3", "left_ring1", "left_ring2", "left_ring3",
    "left_thumb1", "left_thumb2", "left_thumb3",
    "right_index1", "right_index2", "right_index3", "right_middle1", "right_middle2",
    "right_middle3", "right_pinky1", "right_pinky2", "right_pinky3", "right_ring1",
    "right_ring2", "right_ring3", "right_thumb1", "right_thumb2", "right_thumb3",
)
PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)
NUM_JOINTS = 55
NUM_BODY_JOINTS = 22  # pelvis .. right_wrist: the joints the model animates
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}

#: SMPL-X joint index of each of MotionReFit's 28 keypoints, in the reference order.
KEYPOINT_JOINTS: tuple[int, ...] = tuple(range(22)) + (23, 24, 25, 34, 40, 49)
KEYPOINT_NAMES: tuple[str, ...] = tuple(JOINT_NAMES[j] for j in KEYPOINT_JOINTS)
NUM_KEYPOINTS = 28
#: Positions (in the 28-vector) of the 24-joint subset used for evaluation.
EVAL24 = tuple(range(22)) + (24, 26)

#: Parent of each keypoint *within the 28-vector* (eyes hang off head, knuckles off wrists).
KEYPOINT_PARENTS: tuple[int, ...] = tuple(PARENTS[j] for j in range(22)) + (15, 15, 20, 20, 21, 21)

def _mirror_index(names) -> tuple[int, ...]:
    """For each name, the index of its left/right counterpart (itself for centre joints)."""
    names = list(names)

    def other(n: str) -> str:
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if n.startswith(a):
                return b + n[len(a):]
        return n

    return tuple(names.index(other(n)) for n in names)


#: the keypoint that plays each keypoint's role in the mirror image (x -> -x): left <-> right
KEYPOINT_MIRROR: tuple[int, ...] = _mirror_index(KEYPOINT_NAMES)

#: the body parts an edit can change, as model v2's part head predicts them from the instruction (and the
#: add-on's body-part lock, :mod:`core.affect`, reads them): keypoint indices of each part; "root" is the
#: pelvis's path
_HAND = ("index", "middle", "pinky", "ring", "thumb")


def _edit_part(name: str) -> str | None:
    """The edit part a joint/keypoint name belongs to (``None``: none)."""
    for side in ("left_", "right_"):
        if name.startswith(side) and (name[len(side):] in ("collar", "shoulder", "elbow", "wrist")
                                      or name[len(side):].startswith(_HAND)):
            return side + "arm"
    if name.split("_")[-1] in ("hip", "knee", "ankle", "foot"):
        return "legs"
    if name.startswith(("spine", "neck", "head", "jaw")) or "eye" in name:
        return "head_torso"
    return "root" if name == "pelvis" else None


_PART_NAMES = ("left_arm", "right_arm", "legs", "head_torso", "root")
EDIT_PARTS: dict[str, tuple[int, ...]] = {
    part: tuple(i for i, n in enumerate(KEYPOINT_NAMES) if _edit_part(n) == part) for part in _PART_NAMES}
#: the SMPL-X joints (0..54) whose *local rotations* belong to each edit part: a joint's rotation goes with
#: the part of its own keypoint (it turns the bones below it), fingers with their arm, jaw and eyes with the
#: head; "root" is the pelvis (its rotation and, as the root of the tree, its position)
EDIT_PART_JOINTS: dict[str, tuple[int, ...]] = {
    part: tuple(j for j, n in enumerate(JOINT_NAMES) if _edit_part(n) == part) for part in _PART_NAMES}

#: Alternative bone names accepted when reading user rigs (Meshcapade naming).
NAME_ALIASES: dict[str, tuple[str, ...]] = {
    "left_eye_smplhf": ("left_eye",),
    "right_eye_smplhf": ("right_eye",),
}

#: Body-part joint groups (SMPL-X indices), MotionFix/SINC-style.
BODY_PARTS: dict[str, tuple[int, ...]] = {
    "left_arm": (13, 16, 18, 20),
    "right_arm": (14, 17, 19, 21),
    "torso": (3, 6, 9, 12, 15),
    "left_leg": (1, 4, 7, 10),
    "right_leg": (2, 5, 8, 11),
}

# --------------------------------------------------------------------------------------
# The project's neutral skeleton.
#
# Bone lengths (metres) are the Bandai Namco skeleton's BVH offsets (cm -> m) mapped onto
# SMPL-X names: Hips->pelvis, UpperLeg->hip, LowerLeg->knee, Foot->ankle, Toes->foot,
# Spine->spine1, (midpoint of Spine..Chest)->spine2, Chest->spine3, Neck->neck, Head->head,
# Shoulder->collar, UpperArm->shoulder, LowerArm->elbow, Hand->wrist. Directions are the
# project's own T-pose (arms along +-X, legs straight down, feet pointing +Z). The joints the
# Bandai skeleton lacks -- eyes, jaw and fingers -- sit at the fixed, hand-picked offsets
# below in the head and hand frames. ``tests/test_skeleton.py`` checks these lengths against
# the BVH files.
# --------------------------------------------------------------------------------------
_BN = {  # Bandai offsets, metres
    "hip_down": 0.0219248, "hip_side": 0.0646944,
    "spine1": 0.157357, "spine3": 0.0898547, "neck": 0.163773, "head": 0.0645672,
    "collar_up": 0.129942, "collar_side": 0.0498039, "collar_back": 0.00242716,
    "shoulder": 0.0534809, "elbow": 0.243286, "wrist": 0.222916,
    "knee": 0.390811, "ankle": 0.409854, "foot": 0.117543,
}
_FOOT_DROP = 0.045  # the foot (toe-ball) point sits 4.5 cm below the ankle in the T-pose
_ANKLE_HEIGHT = 0.075  # rest ankle height above the floor, so the rest pose stands on y = 0


def _neutral_offsets() -> np.ndarray:
    b = _BN
    o = np.zeros((NUM_JOINTS, 3))

    def put(name: str, xyz) -> None:
        o[JOINT_INDEX[name]] = xyz

    put("pelvis", (0.0, b["hip_down"] + b["knee"] + b["ankle"] + _ANKLE_HEIGHT, 0.0))
    foot_fwd = float(np.sqrt(b["foot"] ** 2 - _FOOT_DROP ** 2))
    for side, s in (("left", 1.0), ("right", -1.0)):
        put(f"{side}_hip", (s * b["hip_side"], -b["hip_down"], 0.0))
        put(f"{side}_knee", (0.0, -b["knee"], 0.0))
        put(f"{side}_ankle", (0.0, -b["ankle"], 0.0))
        put(f"{side}_foot", (0.0, -_FOOT_DROP, foot_fwd))
        put(f"{side}_collar", (s * b["collar_side"], b["collar_up"], -b["collar_back"]))
        put(f"{side}_shoulder", (s * b["shoulder"], 0.0, 0.0))
        put(f"{side}_elbow", (s * b["elbow"], 0.0, 0.0))
        put(f"{side}_wrist", (s * b["wrist"], 0.0, 0.0))
        # Hand: T-pose, palm down, thumb forward (+Z). Knuckles (MCP joints) ~9 cm from the wrist.
        eye = "left_eye_smplhf" if side == "left" else "right_eye_smplhf"
        put(eye, (s * 0.032, 0.055, 0.085))
        for finger, (fx, fz) in {"index": (0.090, 0.025), "middle": (0.093, 0.005),
                                  "ring": (0.088, -0.015), "pinky": (0.080, -0.033)}.items():
            put(f"{side}_{finger}1", (s * fx, 0.0, fz))
            put(f"{side}_{finger}2", (s * 0.035, 0.0, 0.0))
            put(f"{side}_{finger}3", (s * 0.025, 0.0, 0.0))
        put(f"{side}_thumb1", (s * 0.025, -0.012, 0.030))
        put(f"{side}_thumb2", (s * 0.030, 0.0, 0.020))
        put(f"{side}_thumb3", (s * 0.025, 0.0, 0.012))
    put("spine1", (0.0, b["spine1"], 0.0))
    put("spine2", (0.0, 0.5 * b["spine3"], 0.0))
    put("spine3", (0.0, 0.5 * b["spine3"], 0.0))
    put("neck", (0.0, b["neck"], 0.0))
    put("head", (0.0, b["head"], 0.0))
    put("jaw", (0.0, -0.010, 0.050))
    return o


NEUTRAL_OFFSETS: np.ndarray = _neutral_offsets()
NEUTRAL_OFFSETS.setflags(write=False)


@dataclass(frozen=True)
class Skeleton:
    """A rest skeleton on the SMPL-X tree.

    ``offsets``: ``(55, 3)`` float64, metres, model space (Y-up): each joint's rest offset from
    its parent; ``offsets[0]`` is the pelvis rest position. Joint frames are world-aligned at
    rest (SMPL-X convention). ``name`` is informational (e.g. the rig it was read from).
    """

    offsets: np.ndarray
    name: str = "neutral"
    parents: tuple[int, ...] = field(default=PARENTS)

    def __post_init__(self) -> None:
        off = np.array(self.offsets, dtype=np.float64)
        if off.shape != (NUM_JOINTS, 3):
            raise ValueError(f"Skeleton offsets must have shape (55, 3), got {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError("Skeleton offsets contain non-finite values")
        off.setflags(write=False)
        object.__setattr__(self, "offsets", off)

    @property
    def bone_lengths(self) -> np.ndarray:
        """``(55,)`` rest length of each joint's bone to its parent (0 for the root)."""
        lengths = np.linalg.norm(self.offsets, axis=1)
        lengths[0] = 0.0
        return lengths

    def rest_positions(self) -> np.ndarray:
        """``(55, 3)`` world rest positions of all joints (metres, Y-up)."""
        pos = np.zeros((NUM_JOINTS, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] if p < 0 else pos[p] + self.offsets[j]
        return pos

    def __eq__(self, other: object) -> bool:  # arrays need explicit comparison
        return isinstance(other, Skeleton) and np.array_equal(self.offsets, other.offsets)

    def __hash__(self) -> int:
        return hash(self.offsets.tobytes())


def neutral_skeleton() -> Skeleton:
    """The project's own neutral SMPL-X-named skeleton (see module docstring)."""
    return Skeleton(NEUTRAL_OFFSETS, name="motionrefit-neutral")
