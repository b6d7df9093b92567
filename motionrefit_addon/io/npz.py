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
import struct
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..core import quaternion as Q
from ..core.atomic import temp_path
from ..core.axes import BLENDER_FROM_MODEL, Q_BLENDER_FROM_MODEL
from ..core.clip import Clip
from ..core.skeleton import NUM_JOINTS, Skeleton, neutral_skeleton

_Z_FROM_Y = BLENDER_FROM_MODEL          # (x, y, z) -> (x, -z, y): Y-up -> Z-up
_QZ_FROM_Y = Q_BLENDER_FROM_MODEL


class NpzError(ValueError):
    """An ``.npz`` file that is not an SMPL-X motion this reader understands."""


#: Limits of what :func:`read_npz` accepts (beyond them the file is refused with an NpzError):
#: frame count, frame rate, and the magnitude of pose angles (radians), translations and
#: rest offsets (metres).
MAX_FRAMES = 1_000_000
MIN_FPS, MAX_FPS = 1.0, 1000.0
MAX_ABS_VALUE = 1e6
MAX_ABS_OFFSET = 1e3
_POSE_WIDTHS = (165, 66, 156)
#: Keys read, and the most elements each may hold (checked from the array header, before reading).
#: (The small keys get room for a clear shape error after reading.)
_KEY_LIMITS = {"poses": MAX_FRAMES * 165, "trans": MAX_FRAMES * 3, "mocap_frame_rate": 10_000,
               "mocap_framerate": 10_000, "motionrefit_offsets": 10_000, "up_axis": 10_000}
#: What a damaged archive or array can raise while being read (zip, zlib, the .npy header parser).
#: (numpy parses the header dict with tokenize + ast.literal_eval: TokenError, SyntaxError, RecursionError.)
_DECODE_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, TypeError, KeyError,
                  NotImplementedError, RuntimeError, struct.error, OverflowError, UnicodeError, MemoryError,
                  SyntaxError, RecursionError, tokenize.TokenError)


def _detect_up_axis(global_orient_q: np.ndarray) -> str:
    """'Z' if the body's rest up (+Y) mostly points along world +Z, else 'Y'."""
    up = Q.rotate(global_orient_q, np.array([0.0, 1.0, 0.0])).mean(axis=0)
    return "Z" if abs(up[2]) > abs(up[1]) else "Y"


def _read_header(f, version):
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    return np.lib.format._read_array_header(f, version)  # 3.0 (utf-8 field names)


def _read_member(zf: zipfile.ZipFile, key: str, path: Path) -> np.ndarray:
    """One array of the archive, its header checked (no objects, a bounded size) before reading."""
    member = f"{key}.npy"
    try:
        with zf.open(member) as f:
            shape, _fortran, dtype = _read_header(f, np.lib.format.read_magic(f))
        if dtype.hasobject:
            raise NpzError(f"{path}: '{key}' holds Python objects (a pickle), which this reader never loads; "
                           "save the motion with plain numeric arrays (np.savez)")
        count = int(np.prod(shape, dtype=object))
        if count > _KEY_LIMITS[key]:
            most = f"{MAX_FRAMES:,} frames" if key in ("poses", "trans") else f"{_KEY_LIMITS[key]:,} values"
            raise NpzError(f"{path}: '{key}' declares shape {tuple(shape)} ({count:,} values), more than this reader "
                           f"takes (at most {most}); the file is damaged or not an SMPL-X motion")
        with zf.open(member) as f:
            return np.lib.format.read_array(f, allow_pickle=False)
    except NpzError:
        raise
    except _DECODE_ERRORS as exc:
        detail = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise NpzError(f"{path}: '{key}' cannot be read ({type(exc).__name__}: {detail}); the file is damaged or "
                       "truncated: export it again") from None


def _numbers(arr: np.ndarray, key: str, path: Path) -> np.ndarray:
    """``arr`` as float64 if it holds real numbers; NpzError naming ``key`` otherwise."""
    if arr.dtype.kind == "c":
        raise NpzError(f"{path}: '{key}' holds complex numbers ({arr.dtype}); SMPL-X motion data is real-valued: "
                       "save the real part")
    if arr.dtype.kind not in "fiu":
        raise NpzError(f"{path}: '{key}' must hold numbers, got dtype {arr.dtype}")
    with np.errstate(all="ignore"):
        out = arr.astype(np.float64)
    return out


def _check_values(arr: np.ndarray, key: str, path: Path, limit: float, unit: str) -> None:
    bad = ~np.isfinite(arr) | (np.abs(arr) > limit)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        value = arr[where]
        what = "a non-finite value" if not np.isfinite(value) else f"an out-of-range value ({value:g}; at most {limit:g} {unit})"
        row = f" in frame {where[0]}" if arr.ndim == 2 and key != "motionrefit_offsets" else ""
        raise NpzError(f"{path}: '{key}' has {what}{row} at index {list(where)}; export the motion again "
                       "with real values")


def read_npz(path: str | os.PathLike, skeleton: Skeleton | None = None, *, up_axis: str | None = None) -> Clip:
    """Read an AMASS-style SMPL-X ``.npz`` into a model-space (Y-up, metres) :class:`Clip`.

    ``up_axis``: "Y", "Z" or None (use the file's ``up_axis`` key, else detect).
    Raises :class:`NpzError` naming the file, the key and the problem: not a readable zip archive,
    a missing key, a wrong shape or dtype (complex, strings, objects: pickles are never loaded),
    non-finite or out-of-range values, a frame rate outside 1..1000 fps, more than
    :data:`MAX_FRAMES` frames (checked from the array header before anything is read).
    """
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise NpzError(f"{path}: no such file") from None
    except _DECODE_ERRORS as exc:
        hint = " (it looks like a single .npy array)" if _starts_with(path, b"\x93NUMPY") else ""
        raise NpzError(f"{path}: cannot read as .npz{hint}: not a zip archive of arrays ({type(exc).__name__}: "
                       f"{' '.join(str(exc).split())[:160]}); save the motion with numpy.savez") from None
    with zf:
        try:
            keys = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
        except _DECODE_ERRORS as exc:  # pragma: no cover - namelist reads the already parsed directory
            raise NpzError(f"{path}: cannot list the archive ({exc})") from None
        if "poses" not in keys or "trans" not in keys:
            raise NpzError(f"{path}: an SMPL-X motion .npz needs 'poses' (N,165) and 'trans' (N,3); "
                           f"found keys {sorted(keys)[:20]}")
        poses = _numbers(_read_member(zf, "poses", path), "poses", path)
        trans = _numbers(_read_member(zf, "trans", path), "trans", path)
        rate_key = "mocap_frame_rate" if "mocap_frame_rate" in keys else "mocap_framerate"
        if rate_key not in keys:
            raise NpzError(f"{path}: missing 'mocap_frame_rate' (frames per second)")
        rate = _read_member(zf, rate_key, path)
        offsets = (_numbers(_read_member(zf, "motionrefit_offsets", path), "motionrefit_offsets", path)
                   if "motionrefit_offsets" in keys else None)
        file_up = _read_member(zf, "up_axis", path) if "up_axis" in keys else None
    if poses.ndim != 2 or poses.shape[1] not in _POSE_WIDTHS:
        raise NpzError(f"{path}: 'poses' must be (N, 165) SMPL-X axis-angle (or (N, 66) body only, (N, 156) SMPL-H), "
                       f"got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise NpzError(f"{path}: 'trans' must be ({poses.shape[0]}, 3), got {trans.shape}")
    if poses.shape[0] < 1:
        raise NpzError(f"{path}: the motion has no frames")
    _check_values(poses, "poses", path, MAX_ABS_VALUE, "radians")
    _check_values(trans, "trans", path, MAX_ABS_VALUE, "metres")
    if rate.size != 1:
        raise NpzError(f"{path}: '{rate_key}' must be one number (frames per second), got shape {rate.shape}")
    fps = float(_numbers(rate, rate_key, path).reshape(()))
    if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise NpzError(f"{path}: '{rate_key}' must be {MIN_FPS:g} to {MAX_FPS:g} frames per second, got {fps:g}")
    if file_up is not None:
        if file_up.dtype.kind not in "US" or file_up.size != 1:
            raise NpzError(f"{path}: 'up_axis' must be the string 'Y' or 'Z', got {file_up.dtype} {file_up.shape}")
        file_up = file_up.reshape(()).item()
        file_up = file_up.decode("ascii", "replace") if isinstance(file_up, bytes) else str(file_up)
    if offsets is not None:
        if offsets.shape != (NUM_JOINTS, 3):
            raise NpzError(f"{path}: 'motionrefit_offsets' must be ({NUM_JOINTS}, 3), got {offsets.shape}")
        _check_values(offsets, "motionrefit_offsets", path, MAX_ABS_OFFSET, "metres")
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
        raise NpzError(f"{path}: up_axis must be 'Y' or 'Z', got {up[:20]!r}")
    rest_pelvis = skeleton.offsets[0]
    pelvis = rest_pelvis + trans
    if up == "Z":
        qc = np.broadcast_to(Q.conjugate(_QZ_FROM_Y), rot[:, 0].shape)
        rot[:, 0] = Q.multiply(qc, rot[:, 0])
        pelvis = pelvis @ _Z_FROM_Y  # C^T p for row vectors
    meta = {"source": str(path), "format": "npz", "up_axis": up}
    try:
        return Clip(fps, skeleton, Q.make_continuous(rot, axis=0), pelvis, meta=meta)
    except ValueError as exc:  # a guard: the checks above keep every value finite
        raise NpzError(f"{path}: {exc}") from exc


def _starts_with(path: Path, magic: bytes) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(magic)) == magic
    except OSError:
        return False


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
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, poses=poses, trans=trans, mocap_frame_rate=np.float64(clip.fps),
                     betas=np.zeros(16), gender=np.str_("neutral"), surface_model_type=np.str_("smplx"),
                     up_axis=np.str_(up), motionrefit_offsets=np.asarray(clip.skeleton.offsets))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
