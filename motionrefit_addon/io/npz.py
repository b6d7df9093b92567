"""AMASS-style SMPL-X ``.npz`` motion files: read into a :class:`Clip`, write a Clip out.

File layout (the keys AMASS's SMPL-X fits use):

* ``poses``: ``(N, 165)`` float axis-angle, 55 joints x 3 in SMPL-X joint order (global orient,
  21 body joints, jaw, left eye, right eye, 15 left-hand joints, 15 right-hand joints) -- the
  order of :data:`motionrefit_addon.core.skeleton.JOINT_NAMES`;
* ``trans``: ``(N, 3)`` metres, SMPL-X convention: **pelvis world position = rest pelvis + trans**
  (the rest pelvis is *not* rotated by the up-axis change);
* ``mocap_frame_rate``: scalar frames per second (``mocap_framerate`` is accepted when reading);
* written as well: ``betas`` (16 zeros: this project has no shape model), ``gender`` "neutral",
  ``surface_model_type`` "smplx", ``up_axis`` ("Z" or "Y") and ``motionrefit_offsets`` ``(55, 3)``
  (the rest skeleton the motion was made on, so a round trip keeps the bone lengths).

Up axis: AMASS worlds are **Z-up** (its global orientation includes the Y-up -> Z-up turn);
model space is Y-up. Reading honours an ``up_axis`` key when present and otherwise detects
the up axis from where the body's rest "up" (+Y) points under the global orientation. Writing
uses Z-up by default (AMASS-compatible).

Shape: a Clip needs a rest skeleton. A file without ``motionrefit_offsets`` is read onto the
given ``skeleton`` (default: the project's neutral skeleton); betas are ignored because no
SMPL-X model data ships with the project.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..core import quaternion as Q
from ..core.axes import BLENDER_FROM_MODEL, Q_BLENDER_FROM_MODEL
from ..core.clip import Clip
from ..core.skeleton import NUM_JOINTS, Skeleton, neutral_skeleton

_Z_FROM_Y = BLENDER_FROM_MODEL          # (x, y, z) -> (x, -z, y): Y-up -> Z-up
_QZ_FROM_Y = Q_BLENDER_FROM_MODEL


class NpzError(ValueError):
    """An ``.npz`` file that is not an SMPL-X motion this reader understands."""


def _detect_up_axis(global_orient_q: np.ndarray) -> str:
    """'Z' if the body's rest up (+Y) mostly points along world +Z, else 'Y'."""
    up = Q.rotate(global_orient_q, np.array([0.0, 1.0, 0.0])).mean(axis=0)
    return "Z" if abs(up[2]) > abs(up[1]) else "Y"


def read_npz(path: str | os.PathLike, skeleton: Skeleton | None = None, *, up_axis: str | None = None) -> Clip:
    """Read an AMASS-style SMPL-X ``.npz`` into a model-space (Y-up, metres) :class:`Clip`.

    ``up_axis``: "Y", "Z" or None (use the file's ``up_axis`` key, else detect).
    Raises :class:`NpzError` naming the problem (missing key, wrong shape, non-finite values).
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise NpzError(f"{path}: cannot read as .npz ({exc})") from exc
    with data:
        keys = set(data.files)
        if "poses" not in keys or "trans" not in keys:
            raise NpzError(f"{path}: an SMPL-X motion .npz needs 'poses' (N,165) and 'trans' (N,3); "
                           f"found keys {sorted(keys)}")
        poses = np.asarray(data["poses"], dtype=np.float64)
        trans = np.asarray(data["trans"], dtype=np.float64)
        if "mocap_frame_rate" in keys:
            fps = float(data["mocap_frame_rate"])
        elif "mocap_framerate" in keys:
            fps = float(data["mocap_framerate"])
        else:
            raise NpzError(f"{path}: missing 'mocap_frame_rate' (frames per second)")
        offsets = np.asarray(data["motionrefit_offsets"], dtype=np.float64) if "motionrefit_offsets" in keys else None
        file_up = str(data["up_axis"]) if "up_axis" in keys else None
    if poses.ndim != 2 or poses.shape[1] not in (165, 66, 156):
        raise NpzError(f"{path}: 'poses' must be (N, 165) SMPL-X axis-angle (or (N, 66) body only), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise NpzError(f"{path}: 'trans' must be ({poses.shape[0]}, 3), got {trans.shape}")
    if poses.shape[0] < 1:
        raise NpzError(f"{path}: the motion has no frames")
    if not (np.isfinite(poses).all() and np.isfinite(trans).all()):
        raise NpzError(f"{path}: 'poses' or 'trans' contain non-finite values")
    if not fps > 0:
        raise NpzError(f"{path}: mocap_frame_rate must be positive, got {fps}")
    if offsets is not None:
        skeleton = Skeleton(offsets, name=f"npz:{path.stem}")
    skeleton = skeleton or neutral_skeleton()

    n = poses.shape[0]
    aa = np.zeros((n, NUM_JOINTS, 3))
    if poses.shape[1] == 156:  # SMPL-H layout: 22 body + 30 hand joints (no jaw/eyes)
        aa[:, :22] = poses[:, :66].reshape(n, 22, 3)
        aa[:, 25:] = poses[:, 66:].reshape(n, 30, 3)
    else:
        k = poses.shape[1] // 3
        aa[:, :k] = poses.reshape(n, k, 3)
    rot = Q.from_axis_angle(aa)
    up = (up_axis or file_up or _detect_up_axis(rot[:, 0])).upper()
    if up not in ("Y", "Z"):
        raise NpzError(f"{path}: up_axis must be 'Y' or 'Z', got {up!r}")
    rest_pelvis = skeleton.offsets[0]
    pelvis = rest_pelvis + trans
    if up == "Z":
        qc = np.broadcast_to(Q.conjugate(_QZ_FROM_Y), rot[:, 0].shape)
        rot[:, 0] = Q.multiply(qc, rot[:, 0])
        pelvis = pelvis @ _Z_FROM_Y  # C^T p for row vectors
    meta = {"source": str(path), "format": "npz", "up_axis": up}
    return Clip(fps, skeleton, Q.make_continuous(rot, axis=0), pelvis, meta=meta)


def write_npz(clip: Clip, path: str | os.PathLike, *, up_axis: str = "Z") -> Path:
    """Write ``clip`` as an AMASS-style SMPL-X ``.npz`` (atomically: temp file + ``os.replace``).

    ``up_axis="Z"`` (AMASS convention) or ``"Y"`` (model space). Returns the path written."""
    path = Path(path)
    up = up_axis.upper()
    if up not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    rot = np.array(clip.rotations)
    pelvis = np.array(clip.root_positions)
    if up == "Z":
        qc = np.broadcast_to(_QZ_FROM_Y, rot[:, 0].shape)
        rot[:, 0] = Q.multiply(qc, rot[:, 0])
        pelvis = pelvis @ _Z_FROM_Y.T
    trans = pelvis - clip.skeleton.offsets[0]
    poses = Q.to_axis_angle(rot).reshape(clip.num_frames, NUM_JOINTS * 3)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, poses=poses, trans=trans, mocap_frame_rate=np.float64(clip.fps),
                     betas=np.zeros(16), gender=np.str_("neutral"), surface_model_type=np.str_("smplx"),
                     up_axis=np.str_(up), motionrefit_offsets=np.asarray(clip.skeleton.offsets))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
