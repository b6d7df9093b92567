"""Any humanoid BVH -> a Clip on the SMPL-X tree, through the rig maps (numpy only).

:func:`load_humanoid_bvh` is what ``edit``/``import-bvh`` use for a BVH that is not on the SMPL-X
tree: the joints are matched by name against every rig family (:mod:`..core.rigmap`: Bandai,
CMU/MotionBuilder, Mixamo, Unreal, ... in any order, prefixes tolerated) and the motion is
retargeted with :func:`..core.retarget.rig_to_clip`. A Bandai Namco skeleton goes through the
dataset's own loader (:func:`.bandai.bandai_motion_clip`, the one the training data came from),
whatever the file is called. A BVH that is not humanoid raises :class:`~..core.rigmap.RigMapError`
listing the joints that could not be matched.

Conventions: BVH files are Y-up (as the format's custom); units are guessed from the leg
length (centimetres, metres or inches, else scaled to an 0.85 m leg; ``scale=`` overrides).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.clip import Clip
from ..core.retarget import Retarget, RigMotion, rig_to_clip
from ..core.rigmap import RigMap, RigMatch, detect_rig_map
from .bvh import BvhMotion, read_bvh

__all__ = ["bvh_rig_motion", "match_bvh", "guess_bvh_scale", "guess_unit", "rig_leg_length", "load_humanoid_bvh", "TYPICAL_LEG_M"]

#: hip -> knee -> ankle of an adult, metres (only used to guess a BVH's unit)
TYPICAL_LEG_M = 0.85
_UNITS = {"cm": 0.01, "m": 1.0, "inch": 0.0254}


def match_bvh(motion: BvhMotion, rig_map: str | Path | RigMap | None = "auto") -> RigMatch:
    """The best rig-map match of the BVH's joint names (may be incomplete)."""
    parents = {n: (motion.names[p] if p >= 0 else None) for n, p in zip(motion.names, motion.parents)}
    return detect_rig_map(motion.names, parents, rig_map=rig_map)


def guess_bvh_scale(motion: BvhMotion, match: RigMatch) -> tuple[float, str]:
    """``(metres per file unit, unit name)`` from the rest leg length."""
    rest = motion.rest_positions()
    return guess_unit(rig_leg_length({j: rest[motion.index(b)] for j, b in match.bones.items()}))


def rig_leg_length(heads: dict) -> float:
    """Mean hip -> knee -> ankle length of ``{joint: rest head}`` (any unit)."""
    leg = 0.0
    for side in ("left", "right"):
        hip, knee, ankle = (np.asarray(heads[f"{side}_{j}"], dtype=np.float64) for j in ("hip", "knee", "ankle"))
        leg += 0.5 * (np.linalg.norm(knee - hip) + np.linalg.norm(ankle - knee))
    return float(leg)


def guess_unit(leg: float) -> tuple[float, str]:
    """``(metres per unit, name)`` making a leg of ``leg`` units human-sized: centimetres, metres or
    inches when one of them gives a leg within 1.6x of 0.85 m, else the factor giving 0.85 m."""
    if not leg > 0:
        return 1.0, "m"
    best = min(_UNITS, key=lambda u: abs(np.log(leg * _UNITS[u] / TYPICAL_LEG_M)))
    if abs(np.log(leg * _UNITS[best] / TYPICAL_LEG_M)) < np.log(1.6):
        return _UNITS[best], best
    return TYPICAL_LEG_M / leg, "scaled to a 0.85 m leg"


def bvh_rig_motion(motion: BvhMotion, scale: float = 1.0) -> RigMotion:
    """The BVH as a :class:`RigMotion`: rest = the zero pose (OFFSETs), pose basis = the channels
    (a position channel replaces the offset: basis location = value - offset)."""
    J = motion.num_joints
    rest_local = np.tile(np.eye(4), (J, 1, 1))
    rest_local[:, :3, 3] = motion.offsets
    from ..core import quaternion as Q
    basis_rot = Q.to_matrix(motion.local_rotations())
    basis_loc = motion.local_translations() - motion.offsets[None]
    return RigMotion(names=tuple(motion.names), parents=tuple(motion.parents), rest_local=rest_local,
                     basis_rot=basis_rot, basis_loc=basis_loc, to_model=np.eye(3), scale=float(scale),
                     origin=np.zeros(3), fps=motion.fps, meta={"name": Path(motion.path).stem or "bvh",
                                                               "source": motion.path})


def load_humanoid_bvh(path: str | Path, rig_map: str | Path | RigMap | None = "auto", *,
                      scale: float | None = None, generic: bool = False,
                      motion: BvhMotion | None = None) -> tuple[Clip, Retarget | None, RigMatch]:
    """``(clip, retarget state or None, match)`` of any humanoid BVH.

    The Bandai skeleton (unless ``generic``) is loaded by :func:`.bandai.bandai_motion_clip` onto the
    neutral skeleton (the training data's own path; labels only when the file name carries them)
    and returns no retarget state; every other skeleton goes through :func:`rig_to_clip` on its
    own proportions. Raises :class:`~..core.rigmap.RigMapError` naming the unmatched joints."""
    motion = motion or read_bvh(path)
    match = match_bvh(motion, rig_map)
    match.require_complete(f"BVH {Path(path).name}")
    if match.family == "bandai" and not generic and scale is None:
        from .bandai import bandai_labels, bandai_motion_clip
        clip = bandai_motion_clip(motion)
        try:  # labels only when the file keeps its dataset name
            meta = bandai_labels(path)
        except ValueError:
            meta = dict(clip.meta)
        return clip.with_(meta={**meta, "rig_family": "bandai"}), None, match
    unit = "given"
    if scale is None:
        scale, unit = guess_bvh_scale(motion, match)
    clip, state = rig_to_clip(bvh_rig_motion(motion, scale), match)
    return clip.with_(meta={**clip.meta, "bvh_unit": unit, "bvh_scale": scale}), state, match
