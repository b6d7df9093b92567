"""Is this armature one MotionReFit can edit, and if not, why not: one answer for the Edit button's
``poll``, the Rig Mapping panel and the command line (:func:`rig_support`).

An armature is supported when it is

* an SMPL-X rig (:func:`.rig.detect_rig`): read and written by :mod:`.action_io`;
* any other humanoid whose bones a rig map recognises (:mod:`..core.rigmap`: Mixamo, Rigify,
  Unreal, Auto-Rig Pro deform bones, BVH imports, ...), completed or corrected by the mapping the
  user stored on the armature in the Rig Mapping panel (:func:`stored_mapping`), and written
  either on its own bones (they must carry their own keys, not follow constraints) or, for a
  generated Rigify rig, on its FK controls (:func:`rigify_prefix`).

Not supported, each with a one-line reason (:attr:`RigSupport.reason`): non-humanoids and rigs with
joints left unmatched, mappings that break the hierarchy, control rigs whose mapped bones follow
constraints (IK-only rigs, Auto-Rig Pro's live rig: bake onto the deform bones), Rigify rigs
without their FK controls, armatures in Edit Mode.

The stored mapping lives on the armature data (``Armature.motionrefit_rig_mapping``, saved with
the .blend; registered by :mod:`.rig_mapping_ui`); it is read here through the ID properties, so
the command line honours it without the add-on being registered.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..core.rigmap import BODY_JOINTS as _BODY, RigMatch, detect_rig_map, override_match
from . import compat
from .rig import RigError, is_smplx_armature

__all__ = ["RigSupport", "rig_support", "humanoid_match", "stored_mapping", "rigify_prefix", "MAPPING_PROPERTY",
           "driven_bones", "RIGIFY_FK_LEVELS", "RIGIFY_FK_CONTROLS", "RIGIFY_IK_FK",
           "RIGIFY_LOCATION_CONTROLS"]

#: Name of the armature-data property holding the user's joint -> bone mapping.
MAPPING_PROPERTY = "motionrefit_rig_mapping"

#: Rigify human: ORG bone (without ``ORG-``) -> the control that moves it in FK mode, by level
#: (the ORG bones of one level do not depend on each other's controls, so a level is solved at once).
RIGIFY_FK_LEVELS = (
    (("spine", "torso"),),
    (("spine.003", "chest"), ("thigh.L", "thigh_fk.L"), ("thigh.R", "thigh_fk.R")),
    (("spine.003", "spine_fk.003"),),
    (("spine.001", "tweak_spine.001"), ("spine.002", "tweak_spine.002")),
    (("spine.004", "neck"), ("shoulder.L", "shoulder.L"), ("shoulder.R", "shoulder.R"),
     ("shin.L", "shin_fk.L"), ("shin.R", "shin_fk.R")),
    (("spine.006", "head"), ("upper_arm.L", "upper_arm_fk.L"), ("upper_arm.R", "upper_arm_fk.R"),
     ("foot.L", "foot_fk.L"), ("foot.R", "foot_fk.R")),
    (("forearm.L", "forearm_fk.L"), ("forearm.R", "forearm_fk.R")),
    (("hand.L", "hand_fk.L"), ("hand.R", "hand_fk.R")),
)
RIGIFY_FK_CONTROLS = tuple(pair for level in RIGIFY_FK_LEVELS for pair in level)
#: The controls keyed with their location too: ``torso`` (the pelvis path), ``spine_fk.003`` (the parent of
#: ``ORG-spine.003``: where the chest sits, which ``chest`` alone leaves to Rigify's torso-chest interpolation)
#: and the lower spine's tweak bones (the parents of ``ORG-spine.001/.002``).
RIGIFY_LOCATION_CONTROLS = ("torso", "spine_fk.003", "tweak_spine.001", "tweak_spine.002")
#: Rigify's IK/FK switches (1.0 = FK) on the limbs' parent bones.
RIGIFY_IK_FK = ("upper_arm_parent.L", "upper_arm_parent.R", "thigh_parent.L", "thigh_parent.R")

_CACHE: dict = {}
_CACHE_SIZE = 32


@dataclass(frozen=True)
class RigSupport:
    """What :func:`rig_support` found.

    ``kind``: ``"smplx"``, ``"humanoid"`` or ``"unsupported"``; ``writer``: how an edit is written
    back (``"smplx"``, ``"bones"``: the rig's own bones, ``"rigify_fk"``: Rigify's FK controls, ``""``);
    ``reason``: one short line (empty when supported); ``detail``: what matched and what is missing
    (several lines, :meth:`RigMatch.report`); ``match``: the rig-map match (``None`` for SMPL-X)."""

    kind: str
    writer: str = ""
    reason: str = ""
    detail: str = ""
    match: RigMatch | None = None

    @property
    def supported(self) -> bool:
        return self.kind != "unsupported"

    def label(self) -> str:
        """One line for the panel: what the rig is, or why it cannot be edited."""
        if not self.supported:
            return self.reason
        if self.kind == "smplx":
            return "SMPL-X rig"
        m = self.match
        body = sum(1 for j in m.bones if j in _BODY)
        where = " (FK controls)" if self.writer == "rigify_fk" else ""
        return f"{m.rig_map.label.split(' (')[0]}: {body}/{len(_BODY)} joints{where}"

    def require(self, what: str = "") -> "RigSupport":
        """Raise :class:`.rig.RigError` with the reason and the details unless supported."""
        if not self.supported:
            text = f"{what}: {self.reason}" if what else self.reason
            raise RigError(text + (f"\n{self.detail}" if self.detail else ""))
        return self


def stored_mapping(obj) -> dict:
    """``{joint: bone}`` the user set in the Rig Mapping panel for armature ``obj`` (entries with no
    bone left out); ``{}`` when there is none."""
    data = getattr(obj, "data", None)
    if data is None or getattr(obj, "type", None) != "ARMATURE":
        return {}
    group = compat.stored_property(data, MAPPING_PROPERTY)
    if group is None:
        return {}
    out = {}
    for item in group.get("joints", ()) or ():
        joint, bone = item.get("joint", ""), item.get("bone", "")
        if joint and bone:
            out[str(joint)] = str(bone)
    return out


def _bones_and_parents(obj) -> tuple[tuple, tuple]:
    bones = obj.data.bones
    names = tuple(b.name for b in bones)
    parents = tuple(b.parent.name if b.parent is not None else None for b in bones)
    return names, parents


def humanoid_match(obj, rig_map=None) -> RigMatch:
    """The rig-map match of armature ``obj``: ``rig_map`` ``None``/``"auto"``: the best built-in
    family, completed by the user's stored mapping (:func:`stored_mapping`); otherwise that map alone
    (a family name, a preset file, a :class:`~..core.rigmap.RigMap`). Cached on the bone names and
    the mapping, so a panel's redraws do not match the rig again."""
    names, parents = _bones_and_parents(obj)
    auto = rig_map in (None, "auto")
    mapping = tuple(sorted(stored_mapping(obj).items())) if auto else ()
    key = (names, parents, mapping, "auto" if auto else (rig_map if isinstance(rig_map, str) else id(rig_map)))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    parent_map = dict(zip(names, parents))
    match = detect_rig_map(names, parent_map, rig_map="auto" if auto else rig_map)
    if mapping:
        match = override_match(match, dict(mapping), names, parent_map)
    if len(_CACHE) >= _CACHE_SIZE:
        _CACHE.clear()
    _CACHE[key] = match
    return match


def rigify_prefix(obj, match: RigMatch) -> str | None:
    """The ``ORG-`` prefix when ``obj`` is a generated Rigify human rig whose pelvis is mapped to its
    ``<prefix>spine`` bone (edits then go onto its FK controls), else ``None``."""
    pelvis = match.bones.get("pelvis", "")
    if not pelvis.endswith("spine") or "torso" not in obj.pose.bones:
        return None
    return pelvis[: -len("spine")]


def driven_bones(obj, bones) -> list:
    """The bones among ``bones`` that an active constraint drives (keys on them would not play)."""
    pose = obj.pose.bones
    return [b for b in bones if any(not c.mute and c.influence > 0 for c in pose[b].constraints)]


def rig_support(obj, rig_map=None) -> RigSupport:
    """Whether armature ``obj`` can be edited, how its edit is written, and if not, why not (see the
    module docstring). ``rig_map``: as for :func:`humanoid_match`."""
    if obj is None or getattr(obj, "type", None) != "ARMATURE":
        return RigSupport("unsupported", reason="Select an armature (an SMPL-X or another humanoid rig)")
    if obj.mode == "EDIT":
        return RigSupport("unsupported", reason="The armature is in Edit Mode: switch to Object or Pose Mode")
    if rig_map in (None, "auto") and not stored_mapping(obj) and is_smplx_armature(obj):
        return RigSupport("smplx", "smplx")
    match = humanoid_match(obj, rig_map)
    if not match.complete:
        return RigSupport("unsupported", reason=match.short_reason(), detail=match.report(), match=match)
    prefix = rigify_prefix(obj, match)
    if prefix is not None:
        pose = obj.pose.bones
        missing = sorted({c for o, c in RIGIFY_FK_CONTROLS if c not in pose or prefix + o not in pose})
        if missing:
            return RigSupport("unsupported", reason=f"Rigify rig without the FK controls {', '.join(missing[:3])}"
                              f"{', ...' if len(missing) > 3 else ''}: regenerate it from the human meta-rig",
                              detail=match.report(), match=match)
        return RigSupport("humanoid", "rigify_fk", detail=match.report(), match=match)
    driven = driven_bones(obj, match.bones.values())
    if driven:
        return RigSupport("unsupported", reason=f"{len(driven)} mapped bones follow constraints (an IK or control "
                          f"rig, e.g. {driven[0]}): bake onto the deform bones, or map bones that carry keys",
                          detail=match.report(), match=match)
    return RigSupport("humanoid", "bones", detail=match.report(), match=match)
