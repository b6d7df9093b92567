"""BVH (Biovision hierarchy) reading, forward kinematics and writing (numpy only).

Reading (:func:`read_bvh`) accepts any hierarchy: one or more ``ROOT`` s, ``JOINT`` s with 0, 3
or 6 channels in any order (e.g. ``Xposition Yposition Zposition Zrotation Xrotation
Yrotation``), and ``End Site`` s, nested to any depth (the hierarchy is parsed without recursion).
Malformed files raise :class:`BvhError` naming the file, the line and the fix; so do values this
add-on cannot use: a non-finite or out-of-range offset or channel value (``|v| >`` :data:`MAX_ABS_VALUE`),
a frame time outside 1 ms..1 s (1 to 1000 fps), ``Frames: 0``, more than :data:`MAX_JOINTS` joints.

Conventions (the usual BVH ones):

* Units are the file's own (Bandai files are centimetres); nothing is rescaled on reading.
* A rotation channel list ``A B C`` means the joint's local rotation is ``R_A @ R_B @ R_C``
  acting on column vectors (the first listed axis is outermost), angles in degrees.
* A joint's local translation is its ``OFFSET``; when the joint has position channels, the
  channel values *replace* the offset for that frame (Bandai files store the offset itself in
  every joint's position channels, and the root's absolute position in the root's).
* ``v_world = R_parent_global @ (translation + R_local @ ...)``: the usual FK of
  :meth:`BvhMotion.forward_kinematics`.

Writing (:func:`write_bvh`) stores a :class:`~motionrefit_addon.core.clip.Clip` on the SMPL-X
tree: SMPL-X joint names, offsets from the clip's skeleton (centimetres by default), Y-up,
the pelvis with 6 channels and every other joint with ``Zrotation Xrotation Yrotation``. Because
SMPL-X rest frames are world-aligned, the BVH local rotations are the clip's local rotations.
:func:`bvh_to_clip` reads such a file back into a Clip.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import quaternion as Q
from ..core.clip import Clip
from ..core.skeleton import JOINT_NAMES, NAME_ALIASES, NUM_BODY_JOINTS, NUM_JOINTS, PARENTS, Skeleton

__all__ = ["BvhError", "BvhMotion", "read_bvh", "parse_bvh", "write_bvh", "bvh_to_clip",
           "euler_to_quaternions", "quaternions_to_euler_zxy"]

_ROT_CHANNELS = {"Xrotation": 0, "Yrotation": 1, "Zrotation": 2}
_POS_CHANNELS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}


class BvhError(ValueError):
    """A malformed BVH file; the message names the file, the line and what was expected."""


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file.

    * ``names``: joint names in file order (parents precede children).
    * ``parents``: parent index per joint (-1 for a root).
    * ``offsets``: ``(J, 3)`` rest offsets from the parent, file units.
    * ``channels``: per joint, the tuple of channel names in file order.
    * ``end_sites``: per joint, the ``(3,)`` offset of its End Site, or ``None``.
    * ``frame_time``: seconds per frame; ``frames``: ``(F, C)`` raw channel values.
    * ``path``: the source file (informational).
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: tuple[np.ndarray | None, ...]
    frame_time: float
    frames: np.ndarray
    path: str = ""
    _columns: tuple[int, ...] = field(default=(), repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"joint {name!r} not in BVH {self.path or '<string>'} "
                           f"(joints: {', '.join(self.names)})") from None

    def joint_channels(self, j: int) -> np.ndarray:
        """``(F, n)`` raw values of joint ``j``'s channels, in file order."""
        start = self._columns[j]
        return self.frames[:, start:start + len(self.channels[j])]

    def local_rotations(self) -> np.ndarray:
        """``(F, J, 4)`` wxyz local rotation of every joint (identity without rotation channels)."""
        F, J = self.num_frames, self.num_joints
        out = Q.identity((F, J))
        for j in range(J):
            chans = self.channels[j]
            rot = [(k, c) for k, c in enumerate(chans) if c in _ROT_CHANNELS]
            if not rot:
                continue
            vals = self.joint_channels(j)
            order = "".join("XYZ"[_ROT_CHANNELS[c]] for _, c in rot)
            out[:, j] = euler_to_quaternions(vals[:, [k for k, _ in rot]], order)
        return out

    def local_translations(self) -> np.ndarray:
        """``(F, J, 3)`` local translation of every joint (offset, replaced by position channels)."""
        F, J = self.num_frames, self.num_joints
        out = np.broadcast_to(self.offsets, (F, J, 3)).copy()
        for j in range(J):
            vals = None
            for k, c in enumerate(self.channels[j]):
                if c in _POS_CHANNELS:
                    if vals is None:
                        vals = self.joint_channels(j)
                    out[:, j, _POS_CHANNELS[c]] = vals[:, k]
        return out

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (F, J, 3) file units, global rotation matrices (F, J, 3, 3))``."""
        local_r = Q.to_matrix(self.local_rotations())
        local_t = self.local_translations()
        F, J = self.num_frames, self.num_joints
        glob = np.empty((F, J, 3, 3))
        pos = np.empty((F, J, 3))
        for j, p in enumerate(self.parents):
            if p < 0:
                glob[:, j] = local_r[:, j]
                pos[:, j] = local_t[:, j]
            else:
                glob[:, j] = glob[:, p] @ local_r[:, j]
                pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", glob[:, p], local_t[:, j])
        if not np.isfinite(pos).all():  # cannot happen within parse_bvh's limits; kept as a guard
            f, j = (int(i) for i in np.argwhere(~np.isfinite(pos).all(axis=-1))[0])
            raise BvhError(f"{self.path or '<string>'}: joint {self.names[j]!r} has a non-finite position in "
                           f"frame {f} after forward kinematics; the offsets or position channels are too large")
        return pos, glob

    def rest_positions(self) -> np.ndarray:
        """``(J, 3)`` joint positions of the zero pose (all rotations zero, offsets as translations)."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] if p < 0 else pos[p] + self.offsets[j]
        return pos


def euler_to_quaternions(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """``(..., n)`` Euler angles in degrees for the axes in ``order`` (e.g. ``"ZXY"``) to wxyz
    quaternions ``(..., 4)``: ``R = R_order[0] @ R_order[1] @ ...`` (first axis outermost; :func:`Q.from_euler`)."""
    return Q.from_euler(np.radians(np.asarray(angles_deg, dtype=np.float64)), order)


def quaternions_to_euler_zxy(q: np.ndarray) -> np.ndarray:
    """wxyz quaternions ``(..., 4)`` to ``(..., 3)`` degrees ``(z, x, y)`` with ``R = Rz Rx Ry``."""
    return np.degrees(Q.matrix_to_euler(Q.to_matrix(q), "ZXY"))


# ----------------------------------------------------------------------------- parsing


class _Lines:
    """Token stream over the HIERARCHY part, remembering line numbers."""

    def __init__(self, text: str, source: str) -> None:
        self.lines = text.splitlines()
        self.source = source
        self.i = 0  # index of the next line

    def error(self, message: str, line: int | None = None) -> BvhError:
        n = self.i if line is None else line
        return BvhError(f"{self.source}: line {n}: {message}")

    def next_tokens(self, what: str) -> list[str]:
        while self.i < len(self.lines):
            tokens = self.lines[self.i].split()
            self.i += 1
            if tokens:
                return tokens
        raise BvhError(f"{self.source}: unexpected end of file while expecting {what}")


#: Limits of what :func:`parse_bvh` accepts (a file outside them is refused with a BvhError that
#: names the value): frame times of 1 to 1,000 fps, at most this many joints, |values| (offsets and
#: channel values, file units or degrees) at most ``MAX_ABS_VALUE``, and at most ``MAX_JOINT_FRAMES``
#: joints x frames (the forward kinematics holds a 3x3 matrix per joint and frame).
MIN_FRAME_TIME = 1e-3
MAX_FRAME_TIME = 1.0
MAX_JOINTS = 1000
MAX_ABS_VALUE = 1e6
MAX_JOINT_FRAMES = 10_000_000


def _show(tokens: list[str] | str, limit: int = 60) -> str:
    text = tokens if isinstance(tokens, str) else " ".join(tokens)
    return repr(text if len(text) <= limit else text[:limit] + "...")


def _floats(stream: _Lines, tokens: list[str], count: int, what: str) -> np.ndarray:
    if len(tokens) != count:
        raise stream.error(f"{what} needs {count} numbers, got {len(tokens)}: {_show(tokens)}")
    try:
        values = np.array([float(t) for t in tokens])
    except ValueError:
        raise stream.error(f"{what} has a non-numeric value: {_show(tokens)}") from None
    if not np.isfinite(values).all():
        raise stream.error(f"{what} has a non-finite value (nan/inf): {_show(tokens)}; "
                           "re-export the file with real numbers")
    if np.abs(values).max() > MAX_ABS_VALUE:
        raise stream.error(f"{what} value out of range: {_show(tokens)} (at most {MAX_ABS_VALUE:g} in "
                           "magnitude); check the file's units or re-export it")
    return values


def _parse_channels(s: _Lines, t: list[str]) -> tuple[str, ...]:
    if len(t) < 2:
        raise s.error("CHANNELS needs a count")
    try:
        n = int(t[1])
    except ValueError:
        raise s.error(f"CHANNELS count is not an integer: {_show(t[1])}") from None
    chans = tuple(t[2:])
    if len(chans) != n:
        raise s.error(f"CHANNELS says {n} channels but lists {len(chans)}")
    for c in chans:
        if c not in _ROT_CHANNELS and c not in _POS_CHANNELS:
            raise s.error(f"unknown channel {_show(c)} (expected X/Y/Z position/rotation)")
    if len(set(chans)) != len(chans):
        raise s.error(f"repeated channel in {_show(list(chans))}")
    return chans


def parse_bvh(text: str, source: str = "<string>") -> BvhMotion:
    """Parse BVH text (see :func:`read_bvh`)."""
    s = _Lines(text, source)
    tokens = s.next_tokens("HIERARCHY")
    if tokens[0] != "HIERARCHY":
        raise s.error(f"expected 'HIERARCHY', got {_show(tokens[0])}")
    names: list[str] = []
    index: dict[str, int] = {}
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: list[np.ndarray | None] = []

    def open_joint(name: str, parent: int) -> int:
        if name in index:
            raise s.error(f"duplicate joint name {_show(name)}")
        if len(names) >= MAX_JOINTS:
            raise s.error(f"more than {MAX_JOINTS} joints: this is not a character skeleton this add-on can edit")
        j = len(names)
        index[name] = j
        names.append(name)
        parents.append(parent)
        offsets.append(np.zeros(3))
        channels.append(())
        end_sites.append(None)
        t = s.next_tokens("'{'")
        if t != ["{"]:
            raise s.error(f"expected '{{' after joint {_show(name)}, got {_show(t)}")
        return j

    # The hierarchy is walked with an explicit stack (no recursion: any nesting depth parses).
    while True:
        t = s.next_tokens("ROOT or MOTION")
        if t[0] == "ROOT":
            if len(t) < 2:
                raise s.error("ROOT needs a name")
            stack = [(open_joint(" ".join(t[1:]), -1), False)]  # (joint, seen its OFFSET)
            while stack:
                j, seen_offset = stack[-1]
                name = names[j]
                t = s.next_tokens(f"the end of joint {_show(name)}")
                key = t[0]
                if key == "OFFSET":
                    offsets[j] = _floats(s, t[1:], 3, "OFFSET")
                    stack[-1] = (j, True)
                elif key == "CHANNELS":
                    channels[j] = _parse_channels(s, t)
                elif key == "JOINT":
                    if len(t) < 2:
                        raise s.error("JOINT needs a name")
                    stack.append((open_joint(" ".join(t[1:]), j), False))
                elif key == "End" and len(t) >= 2 and t[1] == "Site":
                    if s.next_tokens("'{'") != ["{"]:
                        raise s.error("expected '{' after End Site")
                    t2 = s.next_tokens("End Site OFFSET")
                    if t2[0] != "OFFSET":
                        raise s.error(f"expected OFFSET in End Site, got {_show(t2[0])}")
                    end_sites[j] = _floats(s, t2[1:], 3, "End Site OFFSET")
                    if s.next_tokens("'}'") != ["}"]:
                        raise s.error("expected '}' closing End Site")
                elif key == "}":
                    if not seen_offset:
                        raise s.error(f"joint {_show(name)} has no OFFSET")
                    stack.pop()
                else:
                    raise s.error(f"unexpected {_show(key)} inside joint {_show(name)}")
        elif t[0] == "MOTION":
            break
        else:
            raise s.error(f"expected 'ROOT' or 'MOTION', got {_show(t[0])}")
    if not names:
        raise s.error("no ROOT joint before MOTION")

    t = s.next_tokens("'Frames:'")
    frames_line = s.i
    if len(t) != 2 or t[0] != "Frames:":
        raise s.error(f"expected 'Frames: <count>', got {_show(t)}")
    try:
        num_frames = int(t[1])
    except ValueError:
        raise s.error(f"frame count is not an integer: {_show(t[1])}") from None
    if num_frames < 1:
        raise s.error(f"'Frames: {num_frames}': the file has no motion (at least 1 frame is needed; "
                      "re-export it with its animation)")
    t = s.next_tokens("'Frame Time:'")
    if len(t) != 3 or t[:2] != ["Frame", "Time:"]:
        raise s.error(f"expected 'Frame Time: <seconds>', got {_show(t)}")
    try:
        frame_time = float(t[2])
    except ValueError:
        raise s.error(f"frame time is not a number: {_show(t[2])}") from None
    if not frame_time > 0 or not np.isfinite(frame_time):
        raise s.error(f"frame time must be positive and finite, got {_show(t[2])} "
                      "(seconds per frame, e.g. 0.0333333 for 30 fps)")
    if not MIN_FRAME_TIME <= frame_time <= MAX_FRAME_TIME:
        raise s.error(f"frame time {_show(t[2])} s means {1.0 / frame_time:.3g} fps; expected "
                      f"{MIN_FRAME_TIME:g} to {MAX_FRAME_TIME:g} s per frame ({1 / MAX_FRAME_TIME:g} to "
                      f"{1 / MIN_FRAME_TIME:g} fps), e.g. 0.0333333 for 30 fps: fix the 'Frame Time:' line")

    columns = np.cumsum([0] + [len(c) for c in channels])
    width = int(columns[-1])
    if num_frames * len(names) > MAX_JOINT_FRAMES:
        raise s.error(f"{num_frames} frames x {len(names)} joints is more than this reader handles "
                      f"({MAX_JOINT_FRAMES:,} joint-frames): split the take into shorter files", line=frames_line)
    rows = []
    first_line = s.i
    for line_no in range(s.i, len(s.lines)):
        raw = s.lines[line_no].split()
        if not raw:
            continue
        if len(raw) != width:
            raise s.error(f"frame {len(rows)} has {len(raw)} values, the hierarchy declares "
                          f"{width} channels", line=line_no + 1)
        if len(rows) == num_frames:
            raise s.error(f"'Frames: {num_frames}' but the file holds more frame lines", line=frames_line)
        rows.append(raw)
    if len(rows) != num_frames:
        raise s.error(f"'Frames: {num_frames}' but the file holds {len(rows)} frame lines",
                      line=frames_line)
    try:
        frames = np.array(rows, dtype=np.float64).reshape(num_frames, width)
    except ValueError:  # numpy's parser is stricter than float() (e.g. "1_000"): find the bad value
        frames = np.empty((num_frames, width))
        for k, raw in enumerate(rows):
            for c, v in enumerate(raw):
                try:
                    frames[k, c] = float(v)
                except ValueError:
                    raise s.error(f"non-numeric value {_show(v)} in frame {k}",
                                  line=_nth_nonblank(s.lines, first_line, k) + 1) from None
    bad = ~np.isfinite(frames) | (np.abs(frames) > MAX_ABS_VALUE)
    if bad.any():
        k, c = (int(i) for i in np.argwhere(bad)[0])
        where = f"frame {k}, channel {_channel_name(names, channels, c)}"
        line = _nth_nonblank(s.lines, first_line, k) + 1
        if not np.isfinite(frames[k, c]):
            raise s.error(f"{where}: non-finite value {_show(rows[k][c])} (nan/inf); re-export the file "
                          "with real numbers", line=line)
        raise s.error(f"{where}: value {_show(rows[k][c])} is out of range (at most {MAX_ABS_VALUE:g} in "
                      "magnitude); check the file's units or re-export it", line=line)
    return BvhMotion(tuple(names), tuple(parents), np.array(offsets).reshape(-1, 3), tuple(channels),
                     tuple(end_sites), frame_time, frames, source, tuple(int(c) for c in columns[:-1]))


def _channel_name(names: list[str], channels: list[tuple[str, ...]], column: int) -> str:
    for name, chans in zip(names, channels):
        if column < len(chans):
            return f"{name}.{chans[column]}"
        column -= len(chans)
    return str(column)


def _nth_nonblank(lines: list[str], start: int, n: int) -> int:
    k = -1
    for i in range(start, len(lines)):
        if lines[i].strip():
            k += 1
            if k == n:
                return i
    return len(lines) - 1


def read_bvh(path: str | Path) -> BvhMotion:
    """Read a BVH file (any hierarchy and channel order). Raises :class:`BvhError` when malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BvhError(f"cannot read BVH file {path}: {exc}") from exc
    return parse_bvh(text, str(path))


# ----------------------------------------------------------------------------- writing


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.6f}" for v in values)


def write_bvh(clip: Clip, path: str | Path, *, all_joints: bool = False, scale: float = 100.0) -> Path:
    """Write ``clip`` as a BVH on the SMPL-X tree.

    ``all_joints=False`` writes the 22 body joints (pelvis..right_wrist), ``True`` all 55.
    Positions are multiplied by ``scale`` (100: centimetres, the BVH custom; Blender's importer
    then needs ``global_scale=0.01`` for metres). Axes stay model space (Y-up, facing +Z).
    Leaf joints get an End Site continuing their bone (10 cm up for the head). Returns the path.
    """
    n = NUM_JOINTS if all_joints else NUM_BODY_JOINTS
    off = clip.skeleton.offsets * scale
    children: dict[int, list[int]] = {j: [] for j in range(n)}
    for j in range(1, n):
        children[PARENTS[j]].append(j)
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kind = "ROOT" if j == 0 else "JOINT"
        lines.append(f"{ind}{kind} {JOINT_NAMES[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {_fmt(off[j])}")  # root: the pelvis rest position
        if j == 0:
            lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            d = off[j]
            length = np.linalg.norm(d)
            tip = d / length * min(length, 0.05 * scale) if length > 1e-9 else np.array([0, 0.1 * scale, 0])
            if JOINT_NAMES[j] == "head":
                tip = np.array([0.0, 0.1 * scale, 0.0])
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {_fmt(tip)}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    order = []

    def visit(j: int) -> None:
        order.append(j)
        for c in children[j]:
            visit(c)

    visit(0)
    euler = quaternions_to_euler_zxy(Q.make_continuous(clip.rotations[:, order], axis=0))
    data = np.concatenate([clip.root_positions * scale, euler.reshape(clip.num_frames, -1)], axis=1)
    lines += ["MOTION", f"Frames: {clip.num_frames}", f"Frame Time: {1.0 / clip.fps:.8f}"]
    lines += [_fmt(row) for row in data]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def bvh_to_clip(motion: BvhMotion, *, scale: float = 0.01, skeleton: Skeleton | None = None) -> Clip:
    """A Clip from a BVH on the SMPL-X tree (as written by :func:`write_bvh`, or any BVH whose
    joint names are SMPL-X names with world-aligned rest frames). Positions are multiplied by
    ``scale``; joints missing from the file keep identity rotations and the rest offsets of
    ``skeleton`` (default: offsets read from the file, neutral skeleton for missing joints)."""
    from ..core.skeleton import neutral_skeleton

    index = {}
    for k, name in enumerate(motion.names):
        index[name] = k
        for canon, aliases in NAME_ALIASES.items():
            if name in aliases:
                index[canon] = k
    if "pelvis" not in index:
        raise BvhError(f"{motion.path}: no 'pelvis' joint; this is not a BVH on the SMPL-X tree "
                       "(use read_bvh + your own retargeting for other skeletons)")
    if skeleton is None:
        offs = np.array(neutral_skeleton().offsets)
        for name, k in index.items():
            if name in JOINT_NAMES:
                offs[JOINT_NAMES.index(name)] = motion.offsets[k] * scale
        skeleton = Skeleton(offs, name=Path(motion.path).stem or "bvh")
    local = motion.local_rotations()
    rot = Q.identity((motion.num_frames, NUM_JOINTS))
    for name, k in index.items():
        if name in JOINT_NAMES:
            rot[:, JOINT_NAMES.index(name)] = local[:, k]
    root = motion.local_translations()[:, index["pelvis"]] * scale
    try:
        return Clip(motion.fps, skeleton, rot, root, meta={"source": motion.path})
    except ValueError as exc:  # a guard: parse_bvh's limits keep every value finite
        raise BvhError(f"{motion.path}: {exc}") from exc
