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


def rig_bvh_text(motion: BvhMotion, state: Retarget, clip: Clip) -> str:
    """A BVH on ``motion``'s own hierarchy (names, offsets, channel orders, End Sites) animated by
    ``clip`` -- the clip :func:`load_humanoid_bvh` read from it, possibly edited, same frames -- through
    :func:`..core.retarget.clip_to_rig`. Joints the edit left alone keep their channel values exactly
    (fingers, twist bones, folded spine joints, a root above the hips); changed joints get Euler angles
    in their own channel order (continuous over time) and, where the file has position channels,
    positions. Raises :class:`~..core.retarget.RetargetError` if a changed joint lacks the channels."""
    from ..core import quaternion as Q
    from ..core.retarget import RetargetError, clip_to_rig
    if tuple(state.motion.names) != tuple(motion.names):
        raise RetargetError("the retarget state was not read from this BVH (its joints differ)")
    rot, loc, changed = clip_to_rig(state, clip)
    frames = np.array(motion.frames, dtype=np.float64, copy=True)
    pos_axes = {"Xposition": 0, "Yposition": 1, "Zposition": 2}
    for j in np.nonzero(changed)[0]:
        chans = motion.channels[j]
        start = motion._columns[j]
        rot_cols = [(k, c[0]) for k, c in enumerate(chans) if c.endswith("rotation")]
        pos_cols = [(k, pos_axes[c]) for k, c in enumerate(chans) if c in pos_axes]
        new_rot = not np.allclose(rot[:, j], state.motion.basis_rot[:, j], atol=1e-9, rtol=0)
        new_loc = not np.allclose(loc[:, j], state.motion.basis_loc[:, j], atol=1e-9 / state.motion.scale, rtol=0)
        if new_rot:
            if len(rot_cols) != 3:
                raise RetargetError(f"BVH joint {motion.names[j]!r} has no three rotation channels but the edit "
                                    "rotates it")
            order = "".join(axis for _, axis in rot_cols)
            angles = np.unwrap(Q.matrix_to_euler(rot[:, j], order), axis=0)
            for (k, _), column in zip(rot_cols, angles.T):
                frames[:, start + k] = np.degrees(column)
        if new_loc:
            if len(pos_cols) != 3:
                raise RetargetError(f"BVH joint {motion.names[j]!r} has no position channels but the edit moves "
                                    "it (the pelvis joint needs Xposition Yposition Zposition)")
            value = loc[:, j] + motion.offsets[j]
            for k, axis in pos_cols:
                frames[:, start + k] = value[:, axis]
    return _hierarchy_text(motion) + "".join(
        ["MOTION\n", f"Frames: {motion.num_frames}\n", f"Frame Time: {motion.frame_time:.8f}\n"]
        + [" ".join(f"{v:.6f}" for v in row) + "\n" for row in frames])


def _hierarchy_text(motion: BvhMotion) -> str:
    """The HIERARCHY section of ``motion`` (parents precede children, as read)."""
    children: dict[int, list[int]] = {j: [] for j in range(motion.num_joints)}
    for j, p in enumerate(motion.parents):
        if p >= 0:
            children[p].append(j)
    lines = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        lines.append(f"{ind}{'ROOT' if motion.parents[j] < 0 else 'JOINT'} {motion.names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {fmt(motion.offsets[j])}")
        chans = motion.channels[j]
        lines.append(f"{ind}  CHANNELS {len(chans)}" + "".join(f" {c}" for c in chans))
        for c in children[j]:
            emit(c, depth + 1)
        if motion.end_sites[j] is not None:
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {fmt(motion.end_sites[j])}", f"{ind}  }}"])
        lines.append(f"{ind}}}")

    for j, p in enumerate(motion.parents):
        if p < 0:
            emit(j, 0)
    return "\n".join(lines) + "\n"


def write_rig_bvh(motion: BvhMotion, state: Retarget, clip: Clip, path: str | Path) -> Path:
    """Write :func:`rig_bvh_text` to ``path`` atomically (a temporary file moved into place)."""
    import os

    from ..core.atomic import temp_path
    path = Path(path)
    text = rig_bvh_text(motion, state, clip)
    tmp = temp_path(path)
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
