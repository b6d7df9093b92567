"""Recognise SMPL-X armatures in Blender and describe how to read them.

Supported rigs: the MPI "SMPL-X for Blender" add-on (``*_eye_smplhf`` eyes, metres, bones along
world +Z), the Meshcapade add-on (``*_eye``, centimetre bone positions, bones along +Y, object
scaled 0.01 and rotated to stand in Z-up), the project's own neutral rig
(:mod:`.neutral_rig`), and any armature whose bones carry the SMPL-X joint names (optionally with
a common prefix such as ``SMPLX_``) parented as in SMPL-X, in any bone order, with or without a
``root`` bone above ``pelvis`` and with any extra (ignored) bones.

Required are the 28 joints the model reads (:data:`REQUIRED_JOINTS`: the 22 body joints, both
eyes, both index1 and ring1 knuckles); the others (jaw, remaining finger joints) are optional.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.skeleton import (JOINT_INDEX, JOINT_NAMES, KEYPOINT_JOINTS, NAME_ALIASES, PARENTS)

#: SMPL-X joints an armature must have to be read (the 28 keypoint joints).
REQUIRED_JOINTS: tuple[str, ...] = tuple(JOINT_NAMES[j] for j in sorted(KEYPOINT_JOINTS))


class RigError(ValueError):
    """An armature that cannot be read or written (the message says what to change)."""


class NotSmplxRigError(RigError):
    """The object is not an SMPL-X armature (the message lists the missing bones)."""


@dataclass(frozen=True, eq=False)  # holds arrays: compare fields explicitly
class RigInfo:
    """How an SMPL-X armature maps onto the project's conventions.

    * ``object_name``: the armature object's name.
    * ``variant``: ``"mpi"`` (``*_eye_smplhf`` eye bones) or ``"meshcapade"`` (``*_eye``).
    * ``bone_names``: SMPL-X joint name -> the rig's bone name, for every joint present.
    * ``missing_optional``: SMPL-X joints (jaw, fingers) the rig lacks.
    * ``root_bone``: the top-most bone above ``pelvis`` (e.g. ``"root"``), ``None`` if the
      pelvis bone has no parent; ``pelvis_ancestors`` lists all bones above pelvis, top first.
    * ``extra_bones``: bones that are neither SMPL-X joints nor pelvis ancestors (ignored).
    * ``armature_to_model``: ``(3, 3)`` rotation taking the armature's rest axes to model axes
      (Y-up, body facing +Z, left +X), snapped to the nearest axis permutation.
    * ``bone_axis``: the common rest direction of the bones in armature space, ``"+Z"``,
      ``"+Y"``, ... or ``"mixed"``. ``prefix``: the common bone-name prefix (``""`` usually).
    * ``object_scale``: the armature object's uniform world scale; ``scene_unit_scale``:
      ``scene.unit_settings.scale_length`` (metres per Blender unit);
      ``unit_scale = object_scale * scene_unit_scale``: metres per armature-space unit.
    """

    object_name: str
    variant: str
    bone_names: dict
    missing_optional: tuple
    root_bone: str | None
    pelvis_ancestors: tuple
    extra_bones: tuple
    armature_to_model: np.ndarray
    bone_axis: str
    object_scale: float
    scene_unit_scale: float
    prefix: str = ""

    @property
    def unit_scale(self) -> float:
        return self.object_scale * self.scene_unit_scale

    @property
    def has_root_bone(self) -> bool:
        return self.root_bone is not None


def _bone_lookup(bone_names) -> tuple[str, dict[str, str]]:
    """Find the common prefix (``""``, ``"SMPLX_"``, ...) and map SMPL-X names -> bone names."""
    names = list(bone_names)
    lower = {n.lower(): n for n in names}
    prefixes = [""]
    for n in names:
        if n.lower().endswith("pelvis") and len(n) > len("pelvis"):
            prefixes.append(n[: -len("pelvis")].lower())
    best: tuple[str, dict[str, str]] = ("", {})
    for prefix in prefixes:
        found: dict[str, str] = {}
        for joint in JOINT_NAMES:
            for candidate in (joint,) + NAME_ALIASES.get(joint, ()):
                bone = lower.get(prefix + candidate)
                if bone is not None:
                    found[joint] = bone
                    break
        if len(found) > len(best[1]):
            best = (prefix, found)
    return best


def _snap_axis(v: np.ndarray, exclude: tuple[int, ...] = ()) -> np.ndarray:
    """The signed coordinate axis closest to ``v`` (skipping axes in ``exclude``)."""
    a = np.abs(np.asarray(v, dtype=np.float64))
    for i in exclude:
        a[i] = -1.0
    i = int(np.argmax(a))
    out = np.zeros(3)
    out[i] = 1.0 if v[i] >= 0 else -1.0
    return out


def _axis_label(v: np.ndarray) -> str:
    i = int(np.argmax(np.abs(v)))
    return ("+" if v[i] >= 0 else "-") + "XYZ"[i]


def object_world_matrix(obj) -> np.ndarray:
    """``(4, 4)`` world matrix of ``obj`` from its current transform properties.

    ``obj.matrix_world`` is only refreshed on a depsgraph update, so a script that just set
    ``obj.location`` would read a stale value; for plain object parenting without constraints
    the matrix is rebuilt from ``matrix_basis`` (always current) up the parent chain, otherwise
    ``matrix_world`` is used."""
    if len(obj.constraints) or (obj.parent is not None and obj.parent_type != "OBJECT"):
        return np.array(obj.matrix_world, dtype=np.float64)
    m = np.array(obj.matrix_basis, dtype=np.float64)
    if obj.parent is not None:
        m = object_world_matrix(obj.parent) @ np.array(obj.matrix_parent_inverse, dtype=np.float64) @ m
    return m


def object_scale_rotation(obj) -> tuple[float, np.ndarray, np.ndarray]:
    """``(uniform scale, (3, 3) rotation, (3,) translation)`` of the object's world matrix
    (:func:`object_world_matrix`).

    Raises :class:`RigError` for non-uniform or negative scale, which a rigid skeleton cannot
    represent."""
    m = object_world_matrix(obj)
    lin = m[:3, :3]
    scales = np.linalg.norm(lin, axis=0)
    if scales.min() <= 1e-12:
        raise RigError(f"Armature '{obj.name}' has a zero scale; set its scale to a positive value")
    if scales.max() / scales.min() - 1.0 > 1e-4:
        raise RigError(
            f"Armature '{obj.name}' has a non-uniform world scale {tuple(np.round(scales, 6))}; "
            "apply the scale (Object > Apply > Scale) or give it equal X/Y/Z scale")
    s = float(scales.mean())
    rot = lin / s
    if np.linalg.det(rot) < 0:
        raise RigError(f"Armature '{obj.name}' is mirrored (negative scale); apply the scale first")
    return s, rot, m[:3, 3].copy()


def scene_of(obj):
    """The scene ``obj`` lives in: the context scene if it holds ``obj``, else its first scene."""
    import bpy
    scene = bpy.context.scene
    if scene is not None and obj.name in scene.objects:
        return scene
    scenes = list(obj.users_scene)
    return scenes[0] if scenes else scene


def scene_fps(scene) -> float:
    """Frames per second of ``scene``: ``render.fps / render.fps_base``."""
    return float(scene.render.fps) / float(scene.render.fps_base)


def _scene_unit_scale(obj) -> float:
    scene = scene_of(obj)
    if scene is None:
        return 1.0
    return float(scene.unit_settings.scale_length) or 1.0


def detect_rig(obj) -> RigInfo:
    """Describe the SMPL-X armature ``obj`` (a ``bpy.types.Object`` of type ``ARMATURE``).

    Raises :class:`NotSmplxRigError` when required bones are missing (the message lists them)
    and :class:`RigError` when the bones are SMPL-X but the hierarchy or object transform can't
    be read (the message says how to fix it)."""
    if obj is None:
        raise NotSmplxRigError("No object given: select an SMPL-X armature")
    if getattr(obj, "type", None) != "ARMATURE":
        raise NotSmplxRigError(
            f"'{obj.name}' is a {getattr(obj, 'type', type(obj).__name__)} object, not an armature: "
            "select the SMPL-X armature (the mesh's parent), e.g. 'SMPLX-neutral'")
    if obj.mode == "EDIT":
        raise RigError(f"Armature '{obj.name}' is in Edit Mode; switch to Object or Pose Mode so "
                       "its bones are up to date")
    bones = obj.data.bones
    prefix, found = _bone_lookup(b.name for b in bones)
    missing = [j for j in REQUIRED_JOINTS if j not in found]
    if missing:
        shown = [j + "/" + "/".join(NAME_ALIASES[j]) if j in NAME_ALIASES else j for j in missing]
        raise NotSmplxRigError(
            f"Armature '{obj.name}' is not an SMPL-X rig: {len(missing)} of the {len(REQUIRED_JOINTS)} "
            f"required bones are missing: {', '.join(shown)}. An SMPL-X rig needs bones named after "
            "the SMPL-X joints (pelvis, left_hip, ... right_wrist, both eyes, left/right_index1 and "
            "left/right_ring1; jaw and other fingers optional), parented as in SMPL-X, e.g. the rig "
            "made by the SMPL-X or Meshcapade Blender add-on or the add-on's neutral SMPL-X rig")

    # Hierarchy: every SMPL-X bone (except pelvis) must hang directly under its SMPL-X parent.
    problems = []
    for joint, bone_name in found.items():
        j = JOINT_INDEX[joint]
        bone = bones[bone_name]
        if not bone.use_inherit_rotation or bone.inherit_scale != "FULL":
            problems.append(f"'{bone_name}' does not fully inherit its parent's rotation/scale "
                            "(enable Bone > Relations > Inherit Rotation, Inherit Scale: Full)")
        if PARENTS[j] < 0 and not bone.use_local_location:
            problems.append(f"'{bone_name}' needs Bone > Relations > Local Location enabled")
        parent = bone.parent
        if PARENTS[j] < 0:
            if parent is not None and parent.name in found.values():
                problems.append(f"'{bone_name}' is parented to SMPL-X bone '{parent.name}' "
                                "(pelvis must be the top SMPL-X bone)")
            continue
        want = found.get(JOINT_NAMES[PARENTS[j]])
        if want is None:
            problems.append(f"'{bone_name}' needs its SMPL-X parent "
                            f"'{JOINT_NAMES[PARENTS[j]]}', which is missing")
        elif parent is None or parent.name != want:
            problems.append(f"'{bone_name}' is parented to "
                            f"{repr(parent.name) if parent else 'nothing'} instead of '{want}'")
    if problems:
        raise RigError(f"Armature '{obj.name}' has SMPL-X bone names but cannot be read as SMPL-X: "
                       + "; ".join(problems[:8]) + ("; ..." if len(problems) > 8 else "")
                       + ". Fix the bones' relations (Edit Mode > Bone properties > Relations)")

    ancestors = []
    b = bones[found["pelvis"]].parent
    while b is not None:
        ancestors.append(b.name)
        b = b.parent
    ancestors.reverse()
    used = set(found.values()) | set(ancestors)
    extras = tuple(b.name for b in bones if b.name not in used)

    # Rest geometry in armature space -> armature-to-model axes.
    head = {j: np.array(bones[n].head_local, dtype=np.float64) for j, n in found.items()}
    up = head["neck"] - head["pelvis"]
    left = (head["left_hip"] - head["right_hip"]) + (head["left_shoulder"] - head["right_shoulder"])
    up_axis = _snap_axis(up)
    left_axis = _snap_axis(left, exclude=(int(np.argmax(np.abs(up_axis))),))
    if np.linalg.norm(up) < 1e-9 or np.linalg.norm(left) < 1e-9:
        raise RigError(f"Armature '{obj.name}' has a degenerate rest pose (joints on top of each "
                       "other); it needs a standing rest pose")
    front_axis = np.cross(left_axis, up_axis)
    armature_to_model = np.stack([left_axis, up_axis, front_axis])  # rows: model X, Y, Z

    ys = np.array([np.array(bones[n].matrix_local, dtype=np.float64)[:3, 1] for n in found.values()])
    labels = {_axis_label(v) for v in ys if np.max(np.abs(v)) > 0.999}
    bone_axis = labels.pop() if len(labels) == 1 and np.all(np.max(np.abs(ys), axis=1) > 0.999) else "mixed"

    eye = found["left_eye_smplhf"]
    variant = "mpi" if eye.lower().endswith("smplhf") else "meshcapade"
    scale, _, _ = object_scale_rotation(obj)
    return RigInfo(
        object_name=obj.name,
        variant=variant,
        bone_names=dict(found),
        missing_optional=tuple(j for j in JOINT_NAMES if j not in found),
        root_bone=ancestors[0] if ancestors else None,
        pelvis_ancestors=tuple(ancestors),
        extra_bones=extras,
        armature_to_model=armature_to_model,
        bone_axis=bone_axis,
        object_scale=scale,
        scene_unit_scale=_scene_unit_scale(obj),
        prefix=prefix,
    )


def is_smplx_armature(obj) -> bool:
    """True if :func:`detect_rig` accepts ``obj``."""
    try:
        detect_rig(obj)
    except RigError:
        return False
    return True


def _armature_of(obj):
    """The armature driving ``obj``: itself, its parent, or its Armature modifier's object."""
    if obj is None:
        return None
    if obj.type == "ARMATURE":
        return obj
    if obj.parent is not None and obj.parent.type == "ARMATURE":
        return obj.parent
    for mod in getattr(obj, "modifiers", ()):
        if mod.type == "ARMATURE" and mod.object is not None:
            return mod.object
    return None


def find_smplx_armature(context=None, *, objects=None):
    """The SMPL-X armature the user means, or ``None`` if there is none.

    Looks at the active object first (an armature, or a mesh whose parent / Armature modifier is
    one), then at the selected objects, then at ``objects`` (default: the scene's objects) and
    returns the first SMPL-X armature found there (sorted by name, so the result is stable)."""
    import bpy
    context = context or bpy.context
    candidates = [getattr(context, "active_object", None)]
    candidates += list(getattr(context, "selected_objects", None) or ())
    if objects is None:
        scene = getattr(context, "scene", None)
        objects = scene.objects if scene is not None else ()
    candidates += sorted(objects, key=lambda o: o.name)
    seen = set()
    for obj in candidates:
        arm = _armature_of(obj)
        if arm is None or arm.name in seen:
            continue
        seen.add(arm.name)
        if is_smplx_armature(arm):
            return arm
    return None
