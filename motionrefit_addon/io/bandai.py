"""Bandai Namco Research Motion Dataset -> Clips on the SMPL-X tree (model space, 30 fps).

Pipeline of :func:`load_bandai_clip`:

1. :func:`~motionrefit_addon.io.bvh.read_bvh` + BVH forward kinematics: Bandai joint positions
   (cm) and global rotations. The Bandai world already is model space up to units: Y-up,
   right-handed, a subject walking forward moves along its own ``left x up`` (checked in
   ``tests/core/test_bvh.py``); positions are scaled cm -> m, nothing is rotated, so the clip
   keeps the take's own position and heading.
2. Mapped keypoints (:data:`BANDAI_TO_SMPLX`): Hips->pelvis, UpperLeg->hip, LowerLeg->knee,
   Foot->ankle, Toes->foot, Spine->spine1, midpoint(Spine, Chest)->spine2, Chest->spine3,
   Neck->neck, Head->head, Shoulder->collar, UpperArm->shoulder, LowerArm->elbow, Hand->wrist.
   The skeleton has no eyes or fingers, so the eyes and the index1/ring1 knuckles are placed
   at the *target skeleton's* offsets in the SMPL-X head and hand frames, obtained from the
   Bandai Head/Hand global rotations times a constant per-joint frame offset:

   * head: calibrated from the BVH zero pose, where Chest, Neck and Head share one frame; in it
     the neck offset is "up" and ``Shoulder_L - Shoulder_R`` is "left" (:func:`head_frame_offset`);
   * hands: the hand bone's axis is the LowerArm->Hand offset (+X on the left, -X on the right
     of the Bandai rig); the remaining axis is the rig's convention, found once on standing
     frames of the ``normal`` takes (hands hanging: Bandai local +Y is the back of the left hand
     and the palm of the right one, +Z points to the left thumb and away from the right one),
     so the SMPL-X hand frame is the Bandai frame on the left and the Bandai frame turned 180
     degrees about the bone on the right (:data:`HAND_FRAME_OFFSET`).
3. :func:`~motionrefit_addon.core.fit.fit_rotations` onto the target skeleton (neutral by
   default): bone directions follow the source, bone lengths are the target's. The pelvis
   trajectory is scaled by the ratio of the target's leg length (hip-knee-ankle) to the
   source's (1 for the neutral skeleton, whose bones are the Bandai ones): horizontally about
   the origin, vertically about the take's stance ankle height, so a shorter or longer target
   keeps its feet on the floor and its stride in proportion.

Labels come from the sibling ``.json`` (``{"content": i, "style": j}``, indices into the
dataset's ``cfg/content_label.txt`` / ``cfg/style_label.txt``), or from the file name
(``dataset-N_<content>_<style>_<take>.bvh``) when the JSON is missing.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..core.clip import Clip
from ..core.fit import fit_rotations
from ..core.skeleton import JOINT_INDEX, KEYPOINT_JOINTS, NUM_KEYPOINTS, Skeleton, neutral_skeleton
from .bvh import BvhError, BvhMotion, read_bvh

__all__ = ["BANDAI_TO_SMPLX", "HAND_FRAME_OFFSET", "load_bandai_clip", "bandai_motion_clip", "bandai_keypoints",
           "bandai_labels", "head_frame_offset", "leg_length_ratio", "BANDAI_FPS"]

BANDAI_FPS = 30.0
CM = 0.01

#: SMPL-X joint name -> Bandai joint name(s) whose (mean) position it takes.
BANDAI_TO_SMPLX: dict[str, tuple[str, ...]] = {
    "pelvis": ("Hips",), "left_hip": ("UpperLeg_L",), "right_hip": ("UpperLeg_R",),
    "spine1": ("Spine",), "left_knee": ("LowerLeg_L",), "right_knee": ("LowerLeg_R",),
    "spine2": ("Spine", "Chest"), "left_ankle": ("Foot_L",), "right_ankle": ("Foot_R",),
    "spine3": ("Chest",), "left_foot": ("Toes_L",), "right_foot": ("Toes_R",), "neck": ("Neck",),
    "left_collar": ("Shoulder_L",), "right_collar": ("Shoulder_R",), "head": ("Head",),
    "left_shoulder": ("UpperArm_L",), "right_shoulder": ("UpperArm_R",),
    "left_elbow": ("LowerArm_L",), "right_elbow": ("LowerArm_R",),
    "left_wrist": ("Hand_L",), "right_wrist": ("Hand_R",),
}

#: SMPL-X hand frame = Bandai hand global rotation @ this constant (columns: the SMPL-X hand
#: axes in the Bandai hand's local axes). See the module docstring.
HAND_FRAME_OFFSET: dict[str, np.ndarray] = {
    "Hand_L": np.eye(3),
    "Hand_R": np.diag([1.0, -1.0, -1.0]),
}


def head_frame_offset(motion: BvhMotion) -> np.ndarray:
    """``(3, 3)``: SMPL-X head frame = Bandai Head global rotation @ this, calibrated on the zero
    pose (Chest/Neck/Head frames coincide there): columns = left, up, forward in Head axes."""
    up = motion.offsets[motion.index("Neck")].copy()
    left = motion.offsets[motion.index("Shoulder_L")] - motion.offsets[motion.index("Shoulder_R")]
    up /= np.linalg.norm(up)
    left = left - np.dot(left, up) * up
    left /= np.linalg.norm(left)
    forward = np.cross(left, up)
    return np.stack([left, up, forward], axis=1)


def bandai_keypoints(motion: BvhMotion, skeleton: Skeleton | None = None) -> np.ndarray:
    """``(F, 28, 3)`` SMPL-X keypoints (metres, model space) of a Bandai BVH motion; eyes and
    knuckles at ``skeleton``'s offsets (neutral by default) in the calibrated head/hand frames."""
    sk = skeleton or neutral_skeleton()
    try:
        pos, rot = motion.forward_kinematics()
        idx = {name: motion.index(name) for names in BANDAI_TO_SMPLX.values() for name in names}
    except KeyError as exc:
        raise BvhError(f"{motion.path}: not a Bandai Namco skeleton ({exc.args[0]})") from None
    pos = pos * CM
    kp = np.empty((motion.num_frames, NUM_KEYPOINTS, 3))
    slot = {j: k for k, j in enumerate(KEYPOINT_JOINTS)}
    for smplx, names in BANDAI_TO_SMPLX.items():
        kp[:, slot[JOINT_INDEX[smplx]]] = np.mean([pos[:, idx[n]] for n in names], axis=0)
    head = rot[:, motion.index("Head")] @ head_frame_offset(motion)
    for eye in ("left_eye_smplhf", "right_eye_smplhf"):
        j = JOINT_INDEX[eye]
        kp[:, slot[j]] = kp[:, slot[JOINT_INDEX["head"]]] + head @ sk.offsets[j]
    for side, hand_name in (("left", "Hand_L"), ("right", "Hand_R")):
        hand = rot[:, motion.index(hand_name)] @ HAND_FRAME_OFFSET[hand_name]
        wrist = kp[:, slot[JOINT_INDEX[f"{side}_wrist"]]]
        for finger in ("index1", "ring1"):
            j = JOINT_INDEX[f"{side}_{finger}"]
            kp[:, slot[j]] = wrist + hand @ sk.offsets[j]
    return kp


def leg_length_ratio(motion: BvhMotion, skeleton: Skeleton) -> float:
    """Target leg length (hip->knee->ankle, both sides averaged) over the Bandai source's."""
    src = np.mean([np.linalg.norm(motion.offsets[motion.index(n)])
                   for n in ("LowerLeg_L", "Foot_L", "LowerLeg_R", "Foot_R")]) * 2 * CM
    tgt = np.mean([skeleton.bone_lengths[JOINT_INDEX[n]]
                   for n in ("left_knee", "left_ankle", "right_knee", "right_ankle")]) * 2
    return float(tgt / src)


@functools.lru_cache(maxsize=8)
def _label_lines(path: str) -> tuple[str, ...]:
    return tuple(line.strip() for line in Path(path).read_text(encoding="utf-8").splitlines() if line.strip())


def bandai_labels(path: str | Path) -> dict:
    """``{"content", "style", "dataset", "take", "source"}`` of a Bandai BVH file (labels without
    the ``dataset-N_`` prefix, e.g. ``"walk-turn-left"``, ``"normal"``)."""
    path = Path(path)
    parts = path.stem.split("_")
    if len(parts) != 4 or not parts[0].startswith("dataset-"):
        raise ValueError(f"{path.name}: not a Bandai file name (expected dataset-N_<content>_<style>_<take>.bvh)")
    dataset, content, style, take = parts
    label_json = path.with_suffix(".json")
    cfg = path.parent.parent / "cfg"
    if label_json.exists() and (cfg / "content_label.txt").exists() and (cfg / "style_label.txt").exists():
        labels = json.loads(label_json.read_text(encoding="utf-8"))
        contents = _label_lines(str(cfg / "content_label.txt"))
        styles = _label_lines(str(cfg / "style_label.txt"))
        try:
            content = contents[int(labels["content"])].split("_", 1)[1]
            style = styles[int(labels["style"])].split("_", 1)[1]
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"{label_json}: bad label file ({exc!r}); expected "
                             '{"content": <index>, "style": <index>} within cfg/*_label.txt') from None
    return {"content": content, "style": style, "dataset": dataset, "take": take, "source": str(path)}


def bandai_motion_clip(motion: BvhMotion, skeleton: Skeleton | None = None) -> Clip:
    """A :class:`Clip` on ``skeleton`` (neutral by default) from a parsed Bandai Namco BVH, whatever
    the file is called (``meta`` holds only the source path). Raises :class:`BvhError` when the
    skeleton lacks a Bandai joint or its rest pose is degenerate (e.g. zero-length leg bones)."""
    sk = skeleton or neutral_skeleton()
    missing = [n for names in BANDAI_TO_SMPLX.values() for n in names if n not in motion.names]
    if missing:
        raise BvhError(f"{motion.path}: not a Bandai Namco skeleton (no joint(s) {', '.join(dict.fromkeys(missing))})")
    with np.errstate(all="ignore"):  # degenerate rest poses are reported below, not as warnings
        kp = bandai_keypoints(motion, sk)
        ratio = leg_length_ratio(motion, sk)
    if not (np.isfinite(ratio) and ratio > 0):
        raise BvhError(f"{motion.path}: the Bandai skeleton's leg bones (UpperLeg/LowerLeg/Foot OFFSETs) have zero "
                       "length; the file's hierarchy is damaged: re-export it")
    if not np.isfinite(kp).all():
        raise BvhError(f"{motion.path}: the Bandai skeleton's rest pose is degenerate (the Neck or Shoulder "
                       "OFFSETs are zero or parallel, so the head frame is undefined); re-export the file")
    if abs(ratio - 1.0) > 1e-6:
        # Scale the pelvis path: horizontally about the origin (stride), vertically about the
        # take's stance ankle height (median lower-ankle height), so the feet stay on the floor.
        slot = {j: k for k, j in enumerate(KEYPOINT_JOINTS)}
        ankles = kp[:, [slot[JOINT_INDEX["left_ankle"]], slot[JOINT_INDEX["right_ankle"]]], 1]
        pivot = np.array([0.0, float(np.median(ankles.min(axis=1))), 0.0])
        kp = kp + ((ratio - 1.0) * (kp[:, 0] - pivot))[:, None, :]
    clip = fit_rotations(kp, sk, fps=motion.fps if abs(motion.fps - BANDAI_FPS) > 1e-3 else BANDAI_FPS)
    return clip.with_(meta={"source": motion.path})


def load_bandai_clip(path: str | Path, skeleton: Skeleton | None = None) -> Clip:
    """Load a Bandai Namco BVH as a :class:`Clip` on ``skeleton`` (neutral by default) at 30 fps,
    model space (metres, Y-up), with labels in ``meta`` (see :func:`bandai_labels`; the file must
    keep its dataset name -- :func:`bandai_motion_clip` reads a renamed one, without labels)."""
    clip = bandai_motion_clip(read_bvh(path), skeleton)
    return clip.with_(meta=bandai_labels(path))
