"""Rig maps: which bone of a humanoid rig plays each SMPL-X body joint (bpy-free).

The maps are data, one JSON file per rig family in ``motionrefit_addon/rigmaps/`` (SMPL-X MPI
and Meshcapade, Mixamo, Rigify, Unreal mannequin, Auto-Rig Pro, CMU/MotionBuilder BVH, the
Bandai Namco skeleton, VRM). A file lists, for each left-side and centre joint, the bone
name(s) that play it (the right side is mirrored: ``Left``/``Right``, ``.L``/``.R``, ``_l``/``_r``,
``L_``/``R_``), optionally finger knuckles (``left_index1``, ``left_ring1``) and rest hand frames
(see :mod:`.retarget`). A user mapping (``rig_map=`` path; :func:`save_rig_map` writes one)
has the same format (``"joints": {"pelvis": ["MyHips"], ...}``, every joint listed, no mirroring
needed).

Matching (:func:`match_rig`) is order-free and tolerant:

* case, ``.``/``_``/``-``/space separators are ignored (``thigh.L`` = ``Thigh_L`` = ``thigh_l``);
* any namespace before ``:`` or ``|`` and any prefix ending in a separator is accepted
  (``mixamorig1:LeftArm``, ``ORG-upper_arm.L``, ``CC_Base_...``); when several prefixes match,
  the one that matches most joints wins, ties going to the order of the map's ``prefixes``;
* each bone plays at most one joint; candidates are tried in the order the map lists them
  (so UE5's ``spine_05`` becomes spine3 before UE4's ``spine_03`` is considered);
* with parents given, the nearest mapped bone above a mapped bone must play one of its SMPL-X
  ancestors (extra bones in between are folded in; control rigs such as Rigify parent their
  ``ORG-`` bones to tweak/mechanism bones, which is fine).

:func:`detect_rig_map` tries every family and keeps the best; :class:`RigMatch` reports what
matched, what is missing and which bones are left alone (:meth:`RigMatch.report`).
"""
from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from .skeleton import JOINT_NAMES, PARENTS

__all__ = ["RigMap", "RigMatch", "RigMapError", "BODY_JOINTS", "REQUIRED_BODY_JOINTS", "RIGMAP_DIR",
           "builtin_maps", "load_rig_map", "match_rig", "detect_rig_map", "mirror_name", "save_rig_map",
           "override_match", "FINGER_JOINTS"]

RIGMAP_DIR = Path(__file__).resolve().parent.parent / "rigmaps"
BODY_JOINTS: tuple[str, ...] = JOINT_NAMES[:22]
#: joints a rig must provide to be retargeted; spine2 may be missing (placed half-way).
REQUIRED_BODY_JOINTS: tuple[str, ...] = tuple(j for j in BODY_JOINTS if j != "spine2")
FINGER_JOINTS: tuple[str, ...] = ("left_index1", "left_ring1", "right_index1", "right_ring1")
_SEPARATORS = "._- "
_NS = re.compile(r"^.*[:|]")


class RigMapError(ValueError):
    """A rig map file is malformed or a rig does not match (the message lists what is missing)."""


def _norm(name: str) -> str:
    return re.sub(r"[._\-\s:|]", "", name).lower()


_SIDE_SWAPS = (
    (re.compile(r"Left"), "Right"), (re.compile(r"left"), "right"), (re.compile(r"LEFT"), "RIGHT"),
    (re.compile(r"([._\-])L$"), r"\1R"), (re.compile(r"([._\-])l$"), r"\1r"),
    (re.compile(r"([._\-])L([._\-])"), r"\1R\2"), (re.compile(r"([._\-])l([._\-])"), r"\1r\2"),
    (re.compile(r"^L([_.\-])"), r"R\1"), (re.compile(r"^l([_.\-])"), r"r\1"),
    (re.compile(r"^L(?=[A-Z])"), "R"),
)


def mirror_name(name: str) -> str:
    """The right-side counterpart of a left-side bone name (``LeftArm`` -> ``RightArm``,
    ``thigh.L`` -> ``thigh.R``, ``thigh_l`` -> ``thigh_r``, ``f_index.01.L`` -> ``f_index.01.R``,
    ``L_Hand`` -> ``R_Hand``); the name itself if it has no side token."""
    for pattern, repl in _SIDE_SWAPS:
        new, n = pattern.subn(repl, name)
        if n:
            return new
    return name


def _mirror_joint(joint: str) -> str | None:
    return "right_" + joint[5:] if joint.startswith("left_") else None


@dataclass(frozen=True)
class RigMap:
    """One rig family's map (see the module docstring for the file format).

    ``joints``: SMPL-X joint -> candidate bone names (both sides, mirrored where the file gives
    only the left); ``order``: the joints in matching order; ``rest_hand_frames``: optional
    ``{"left_wrist": 3x3 rows, ...}``."""

    family: str
    label: str
    joints: dict
    order: tuple
    prefixes: tuple = ()
    priority: int = 50
    notes: str = ""
    rest_hand_frames: dict = field(default_factory=dict)
    path: str = ""

    @staticmethod
    def from_dict(data: dict, path: str = "") -> "RigMap":
        where = path or "rig map"
        if not isinstance(data, dict) or not isinstance(data.get("joints"), dict):
            raise RigMapError(f"{where}: expected a JSON object with a \"joints\" object "
                              '({"joints": {"pelvis": ["Hips"], ...}})')
        raw = dict(data["joints"])
        raw.update(data.get("fingers") or {})
        joints: dict[str, tuple[str, ...]] = {}
        order: list[str] = []
        for joint, names in raw.items():
            if joint not in JOINT_NAMES:
                raise RigMapError(f"{where}: {joint!r} is not an SMPL-X joint name (e.g. pelvis, left_hip, "
                                  "left_index1)")
            if isinstance(names, str):
                names = [names]
            if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
                raise RigMapError(f"{where}: joint {joint!r} needs a bone name or a list of bone names")
            joints[joint] = tuple(names)
            order.append(joint)
        for joint in list(order):
            other = _mirror_joint(joint)
            if other is not None and other not in joints:
                joints[other] = tuple(mirror_name(n) for n in joints[joint])
                order.insert(order.index(joint) + 1, other)
        hands = {}
        for key, rows in (data.get("rest_hand_frames") or {}).items():
            if key not in ("left_wrist", "right_wrist"):
                raise RigMapError(f"{where}: rest_hand_frames keys are left_wrist/right_wrist, got {key!r}")
            hands[key] = tuple(tuple(float(v) for v in row) for row in rows)
        return RigMap(family=str(data.get("family") or Path(path).stem or "custom"),
                      label=str(data.get("label") or data.get("family") or "custom map"),
                      joints=joints, order=tuple(order), prefixes=tuple(data.get("prefixes") or ()),
                      priority=int(data.get("priority", 50)), notes=str(data.get("notes", "")),
                      rest_hand_frames=hands, path=path)

    def to_dict(self) -> dict:
        return {"family": self.family, "label": self.label, "priority": self.priority,
                "prefixes": list(self.prefixes), "notes": self.notes,
                "joints": {j: list(self.joints[j]) for j in self.order}}


def load_rig_map(path: str | Path) -> RigMap:
    """Read a rig map JSON file (a built-in family file or a saved user mapping)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise RigMapError(f"cannot read rig map {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise RigMapError(f"{path}: not valid JSON ({exc})") from exc
    return RigMap.from_dict(data, str(path))


def save_rig_map(mapping: dict, path: str | Path, *, label: str = "custom mapping",
                 rest_hand_frames: dict | None = None) -> Path:
    """Write an explicit ``{joint: bone}`` mapping as a rig map file (a preset: the same format as the
    built-in ``rigmaps/*.json``, loadable with ``rig_map=path`` / ``--rig-map FILE``) and return its path.
    ``rest_hand_frames``: the detected family's, for rigs whose rest pose is not a T/A-pose."""
    path = Path(path)
    data = {"family": path.stem, "label": label, "priority": 0,
            "joints": {j: [mapping[j]] for j in JOINT_NAMES if mapping.get(j)}}
    if rest_hand_frames:
        data["rest_hand_frames"] = {k: [list(map(float, row)) for row in v] for k, v in rest_hand_frames.items()}
    RigMap.from_dict(data, str(path))  # validate
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    return path


@functools.lru_cache(maxsize=1)
def builtin_maps() -> tuple[RigMap, ...]:
    """Every map in :data:`RIGMAP_DIR`, by priority."""
    maps = [load_rig_map(p) for p in sorted(RIGMAP_DIR.glob("*.json"))]
    return tuple(sorted(maps, key=lambda m: (m.priority, m.family)))


@dataclass(frozen=True)
class RigMatch:
    """The result of matching a rig's bones against a :class:`RigMap`.

    ``bones``: SMPL-X joint -> bone name for every matched joint; ``missing``: required body
    joints without a bone; ``missing_optional``: spine2 / knuckles without one; ``prefix``: the
    common prefix found (``"mixamorig1:"``, ``"ORG-"``, ``""``); ``unmapped``: bones that keep their
    own animation; ``problems``: hierarchy violations."""

    rig_map: RigMap
    bones: dict
    missing: tuple
    missing_optional: tuple
    prefix: str
    unmapped: tuple
    problems: tuple = ()

    @property
    def family(self) -> str:
        return self.rig_map.family

    @property
    def complete(self) -> bool:
        return not self.missing and not self.problems

    @property
    def score(self) -> int:
        return sum(1 for j in BODY_JOINTS if j in self.bones) - 2 * len(self.problems)

    def report(self) -> str:
        """Several lines: family, what matched, what is missing, what is left alone."""
        body = [j for j in BODY_JOINTS if j in self.bones]
        lines = [f"rig map: {self.rig_map.label} ({self.family}); prefix {self.prefix!r}; "
                 f"{len(body)}/{len(BODY_JOINTS)} body joints matched"]
        lines += [f"  {j:<15} <- {self.bones[j]}" for j in JOINT_NAMES if j in self.bones]
        if self.missing:
            lines.append("  missing (required): " + ", ".join(
                f"{j} (e.g. {self.rig_map.joints[j][0]!r})" if j in self.rig_map.joints else j
                for j in self.missing))
        if self.missing_optional:
            lines.append("  missing (optional): " + ", ".join(self.missing_optional))
        lines += [f"  problem: {p}" for p in self.problems]
        if self.unmapped:
            shown = ", ".join(self.unmapped[:12]) + (f", ... ({len(self.unmapped)} in all)"
                                                     if len(self.unmapped) > 12 else "")
            lines.append(f"  kept as they are: {shown}")
        return "\n".join(lines)

    def short_reason(self) -> str:
        """One short line saying why the rig cannot be retargeted ("" when it can): for a panel's
        disabled button, a poll message or a one-line log."""
        if self.complete:
            return ""
        n = len(self.missing)
        if n > len(REQUIRED_BODY_JOINTS) // 2:
            return (f"Not a humanoid rig: {n} of {len(REQUIRED_BODY_JOINTS)} joints unmatched "
                    "\u2014 set them under Rig Mapping")
        if self.problems:
            return f"Rig mapping problem: {self.problems[0]}"
        shown = ", ".join(self.missing[:3]) + (", ..." if n > 3 else "")
        return f"{n} of {len(REQUIRED_BODY_JOINTS)} joints unmatched ({shown}) \u2014 set them under Rig Mapping"

    def require_complete(self, what: str = "the rig") -> "RigMatch":
        """Raise :class:`RigMapError` naming every missing joint unless the match is complete."""
        if self.complete:
            return self
        msg = [f"{what} is not a humanoid this tool can retarget: best match is {self.rig_map.label}"]
        if self.missing:
            msg.append(f"no bone for {len(self.missing)} of the {len(REQUIRED_BODY_JOINTS)} required joints: "
                       + ", ".join(f"{j} (e.g. {'/'.join(self.rig_map.joints.get(j, ('?',))[:2])})"
                                   for j in self.missing))
        if self.problems:
            msg.append("; ".join(self.problems))
        msg.append("rename those bones, or write a rig map naming them (JSON like the files in "
                   "motionrefit_addon/rigmaps/: {\"joints\": {\"pelvis\": [\"MyHips\"], ...}}) and pass it as rig_map")
        raise RigMapError(". ".join(msg))


def _candidates(bone_names: Sequence[str]) -> dict[str, list[tuple[str, str]]]:
    """``{normalised tail: [(prefix, bone), ...]}`` for every prefix split of every bone name."""
    out: dict[str, list[tuple[str, str]]] = {}
    for bone in bone_names:
        ns = _NS.match(bone)
        start = ns.end() if ns else 0
        splits = [start] + [i + 1 for i in range(start, len(bone) - 1) if bone[i] in _SEPARATORS]
        for i in splits:
            key = _norm(bone[i:])
            if key:
                out.setdefault(key, []).append((bone[:i], bone))
    return out


def match_rig(bone_names: Iterable[str], rig_map: RigMap, parents: dict | None = None) -> RigMatch:
    """Match ``bone_names`` (any order) against ``rig_map``; ``parents``: optional
    ``{bone: parent bone or None}`` for the hierarchy check."""
    names = list(bone_names)
    table = _candidates(names)
    # Which prefix matches most joints (ties: the map's own prefix order, then the shortest).
    votes: dict[str, int] = {}
    for joint in rig_map.order:
        seen = set()
        for cand in rig_map.joints[joint]:
            for prefix, _ in table.get(_norm(cand), ()):
                seen.add(prefix)
        for prefix in seen:
            votes[prefix] = votes.get(prefix, 0) + 1
    preferred = {p: i for i, p in enumerate(rig_map.prefixes)}
    ranked = sorted(votes, key=lambda p: (-votes[p], preferred.get(p, len(preferred)), len(p)))
    prefix = ranked[0] if ranked else ""
    used: set[str] = set()
    bones: dict[str, str] = {}
    for joint in rig_map.order:
        pick = None
        for cand in rig_map.joints[joint]:
            options = [(p, b) for p, b in table.get(_norm(cand), ()) if b not in used]
            options.sort(key=lambda pb: (pb[0] != prefix, preferred.get(pb[0], len(preferred)), len(pb[0])))
            if options:
                pick = options[0][1]
                break
        if pick is not None:
            bones[joint] = pick
            used.add(pick)
    return _finish_match(rig_map, names, bones, prefix, parents)


def _finish_match(rig_map: RigMap, names: Sequence[str], bones: dict, prefix: str, parents: dict | None,
                  problems: Sequence[str] = ()) -> RigMatch:
    """The :class:`RigMatch` for ``bones`` (joint -> bone): hierarchy check, missing and unmapped."""
    problems = list(problems)
    if parents is not None:
        # The nearest mapped bone above each mapped bone must play an SMPL-X ancestor of its joint
        # (a left knee under the right hip is a wrong match); unmapped bones in between (folded
        # spine bones, Rigify's tweak/MCH bones) and no mapped bone above at all are fine.
        joint_of = {b: j for j, b in bones.items()}
        for joint, bone in bones.items():
            ancestors = set()
            p = PARENTS[JOINT_NAMES.index(joint)]
            while p >= 0:
                ancestors.add(JOINT_NAMES[p])
                p = PARENTS[p]
            b, seen = parents.get(bone), set()
            while b is not None and b not in joint_of and b not in seen:
                seen.add(b)
                b = parents.get(b)
            if b is not None and b in joint_of and joint_of[b] not in ancestors:
                problems.append(f"bone {bone!r} ({joint}) hangs below {b!r} ({joint_of[b]}), "
                                f"which is not one of its SMPL-X parents")
    used = set(bones.values())
    missing = tuple(j for j in REQUIRED_BODY_JOINTS if j not in bones)
    optional = tuple(j for j in ("spine2",) + FINGER_JOINTS if j not in bones)
    unmapped = tuple(n for n in names if n not in used)
    return RigMatch(rig_map, dict(bones), missing, optional, prefix, unmapped, tuple(problems))


def override_match(match: RigMatch, mapping: dict, bone_names: Iterable[str],
                   parents: dict | None = None) -> RigMatch:
    """``match`` with the joints of ``mapping`` (``{joint: bone}``, e.g. what the user picked in the
    Rig Mapping panel; an empty bone leaves the detected one) set to those bones. The family, prefix
    and rest hand frames stay the detected map's; a bone picked for one joint is taken from any
    other joint that had it; a bone the rig does not have is reported as a problem."""
    names = list(bone_names)
    present = set(names)
    bones = dict(match.bones)
    problems = []
    for joint, bone in mapping.items():
        if joint not in JOINT_NAMES:
            raise RigMapError(f"{joint!r} is not an SMPL-X joint name (e.g. pelvis, left_hip, left_index1)")
        if not bone:
            continue
        if bone not in present:
            problems.append(f"bone {bone!r} (set for {joint}) is not in the rig")
            bones.pop(joint, None)
            continue
        for other, b in list(bones.items()):
            if b == bone and other != joint:
                del bones[other]
        bones[joint] = bone
    return _finish_match(match.rig_map, names, bones, match.prefix, parents, problems)


def detect_rig_map(bone_names: Iterable[str], parents: dict | None = None, *,
                   rig_map: str | Path | RigMap | None = "auto",
                   families: Sequence[str] | None = None) -> RigMatch:
    """The best :class:`RigMatch` of ``bone_names`` over the built-in families (``rig_map="auto"``
    or ``None``), or against one given map (a :class:`RigMap`, a family name such as ``"mixamo"``,
    or a JSON file path). The result may be incomplete: call :meth:`RigMatch.require_complete`."""
    names = list(bone_names)
    if isinstance(rig_map, RigMap):
        return match_rig(names, rig_map, parents)
    if rig_map not in (None, "auto"):
        by_family = {m.family: m for m in builtin_maps()}
        if str(rig_map) in by_family:
            return match_rig(names, by_family[str(rig_map)], parents)
        return match_rig(names, load_rig_map(rig_map), parents)
    maps = [m for m in builtin_maps() if families is None or m.family in families]
    best = None
    for m in maps:
        result = match_rig(names, m, parents)
        key = (result.complete, result.score, -m.priority)
        if best is None or key > best[0]:
            best = (key, result)
    return best[1]
