"""An SMPL-X-named armature built from the project's own neutral skeleton (no SMPL-X files).

Two bone conventions, matching the two SMPL-X Blender add-ons:

* ``naming="mpi"`` (MPI "SMPL-X for Blender"): a ``root`` bone at the origin plus the 55
  SMPL-X joints with ``*_eye_smplhf`` eyes; bone heads at the joints in metres (Blender
  coordinates ``(x, -z, y)`` of the model-space joints); every bone points along world +Z,
  length 0.1, roll 0, so ``bone.matrix_local`` is ``[[1,0,0],[0,0,-1],[0,1,0]]`` (the
  model->Blender axis map); identity object transform.
* ``naming="meshcapade"`` (Meshcapade add-on): ``*_eye`` eyes; bone heads at the model-space
  (Y-up) joints in centimetres, bones along +Y (length 10, ``matrix_local`` = identity); the
  object is scaled 0.01 and rotated +90 degrees about X, FBX-style, so it stands in Z-up
  exactly where the MPI rig stands.

Both rest poses are the skeleton's T-pose; pose bones use ``QUATERNION`` rotation mode.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

import bpy

from ..core.axes import points_to_blender
from ..core.skeleton import JOINT_NAMES, NAME_ALIASES, PARENTS, Skeleton, neutral_skeleton

NAMINGS = ("mpi", "meshcapade")
ROOT_BONE = "root"
#: Example non-SMPL-X bones (name, parent SMPL-X joint or None) for tests and demos: a prop
#: held in the right hand and a free-floating IK target.
EXAMPLE_EXTRA_BONES: tuple[tuple[str, str | None], ...] = (("prop", "right_wrist"),
                                                           ("ik_target_left_foot", None))


def bone_name(joint: str, naming: str) -> str:
    """The rig's bone name for SMPL-X joint ``joint`` under ``naming``."""
    if naming == "meshcapade" and joint in NAME_ALIASES:
        return NAME_ALIASES[joint][0]
    return joint


def _edit_mode(obj):
    """Enter edit mode on ``obj`` (linking it to the context scene for the duration if it is not
    in the current view layer); returns ``restore(keep_active)`` that goes back to object mode."""
    view_layer = bpy.context.view_layer
    view_layer.update()  # view-layer bases are synced lazily after linking
    temp_link = None
    if obj.name not in view_layer.objects:
        temp_link = bpy.context.scene.collection
        temp_link.objects.link(obj)
        view_layer.update()
    if bpy.context.mode != "OBJECT" and bpy.context.object is not None:
        bpy.ops.object.mode_set(mode="OBJECT")
    previous_active = view_layer.objects.active
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")

    def restore(keep_active: bool) -> None:
        bpy.ops.object.mode_set(mode="OBJECT")
        if temp_link is not None:
            temp_link.objects.unlink(obj)
            view_layer.objects.active = previous_active
        elif not keep_active:
            view_layer.objects.active = previous_active

    return restore


def create_neutral_rig(scene_or_collection=None, name: str = "SMPLX-neutral", naming: str = "mpi",
                       skeleton: Skeleton | None = None, *, root_bone: bool = True,
                       extra_bones: Iterable[tuple[str, str | None]] = (),
                       bone_order: Sequence[str] | None = None, shuffle_seed: int | None = None,
                       omit_joints: Iterable[str] = ()):
    """Create and return an SMPL-X armature object built from ``skeleton`` (default the neutral one).

    * ``scene_or_collection``: a ``bpy.types.Scene`` (its master collection) or a
      ``bpy.types.Collection`` to link the object into; default the context scene.
    * ``naming``: ``"mpi"`` or ``"meshcapade"`` (see module docstring).
    * ``root_bone``: add a ``root`` bone at the origin above ``pelvis`` (both add-ons do).
    * ``extra_bones``: ``(name, parent)`` pairs of non-SMPL-X bones to add; ``parent`` is an
      SMPL-X joint name, an earlier extra bone, or ``None``. Each sits 5 cm from its parent.
    * ``bone_order`` / ``shuffle_seed``: create the bones in this order of SMPL-X joint names /
      in a seeded random order (readers must not depend on bone order).
    * ``omit_joints``: SMPL-X joints to leave out (with everything below them), e.g. the finger
      tips, to mimic rigs that lack optional joints.
    The new object becomes the active object."""
    if naming not in NAMINGS:
        raise ValueError(f"naming must be one of {NAMINGS}, got {naming!r}")
    skeleton = skeleton or neutral_skeleton()
    if scene_or_collection is None:
        scene_or_collection = bpy.context.scene
    collection = (scene_or_collection.collection if isinstance(scene_or_collection, bpy.types.Scene)
                  else scene_or_collection)
    if not isinstance(collection, bpy.types.Collection):
        raise TypeError("scene_or_collection must be a bpy.types.Scene or bpy.types.Collection")

    rest = skeleton.rest_positions()  # (55, 3) metres, model space
    if naming == "mpi":
        heads = points_to_blender(rest)
        bone_vec = np.array([0.0, 0.0, 0.1])
        extra_step = np.array([0.0, 0.0, 0.05])
    else:
        heads = rest * 100.0
        bone_vec = np.array([0.0, 10.0, 0.0])
        extra_step = np.array([0.0, 5.0, 0.0])

    order = list(bone_order) if bone_order is not None else list(JOINT_NAMES)
    if sorted(order) != sorted(JOINT_NAMES):
        raise ValueError("bone_order must be a permutation of the 55 SMPL-X joint names")
    if shuffle_seed is not None:
        np.random.default_rng(shuffle_seed).shuffle(order)
    omitted = set(omit_joints)
    unknown = omitted - set(JOINT_NAMES)
    if unknown:
        raise ValueError(f"omit_joints: unknown SMPL-X joints {sorted(unknown)}")
    for j, joint in enumerate(JOINT_NAMES):  # parents come first: drop whole subtrees
        if PARENTS[j] >= 0 and JOINT_NAMES[PARENTS[j]] in omitted:
            omitted.add(joint)
    order = [j for j in order if j not in omitted]

    armature = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, armature)
    collection.objects.link(obj)
    if naming == "meshcapade":
        obj.rotation_mode = "XYZ"
        obj.rotation_euler = (math.pi / 2.0, 0.0, 0.0)
        obj.scale = (0.01, 0.01, 0.01)

    restore = _edit_mode(obj)
    try:
        edit_bones = armature.edit_bones
        made = {}
        if root_bone:
            eb = edit_bones.new(ROOT_BONE)
            eb.head, eb.tail, eb.roll = (0.0, 0.0, 0.0), tuple(bone_vec), 0.0
            made[ROOT_BONE] = eb
        for joint in order:
            j = JOINT_NAMES.index(joint)
            eb = edit_bones.new(bone_name(joint, naming))
            eb.head = tuple(heads[j])
            eb.tail = tuple(heads[j] + bone_vec)
            eb.roll = 0.0
            made[joint] = eb
        for joint in order:
            p = PARENTS[JOINT_NAMES.index(joint)]
            if p >= 0:
                made[joint].parent = made[JOINT_NAMES[p]]
            elif root_bone:
                made[joint].parent = made[ROOT_BONE]
        for extra, parent in extra_bones:
            if extra in made or extra in JOINT_NAMES:
                raise ValueError(f"extra bone name {extra!r} clashes with an existing bone")
            if parent is not None and parent not in made:
                raise ValueError(f"extra bone {extra!r}: unknown parent {parent!r}")
            base = np.array(made[parent].head) if parent is not None else np.zeros(3)
            eb = edit_bones.new(extra)
            eb.head = tuple(base + extra_step)
            eb.tail = tuple(base + extra_step + bone_vec)
            eb.roll = 0.0
            if parent is not None:
                eb.parent = made[parent]
            made[extra] = eb
    finally:
        restore(keep_active=True)
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    if obj.name in bpy.context.view_layer.objects:
        obj.select_set(True)
    return obj
