"""Rig building and detection against real Blender (bpy 4.2 and 5.0)."""
from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender.action_io import rig_skeleton  # noqa: E402
from motionrefit_addon.blender.neutral_rig import EXAMPLE_EXTRA_BONES, create_neutral_rig  # noqa: E402
from motionrefit_addon.blender.rig import (REQUIRED_JOINTS, NotSmplxRigError, RigError,  # noqa: E402
                                           detect_rig, find_smplx_armature, is_smplx_armature)
from motionrefit_addon.core.axes import BLENDER_FROM_MODEL, MODEL_FROM_BLENDER, points_to_blender  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_NAMES, PARENTS, neutral_skeleton  # noqa: E402

pytestmark = pytest.mark.blender


def _world_heads(obj, names):
    bpy.context.view_layer.update()
    mw = np.array(obj.matrix_world)
    heads = np.array([obj.data.bones[n].head_local[:] for n in names])
    return heads @ mw[:3, :3].T + mw[:3, 3]


def test_mpi_neutral_rig_matches_the_mpi_addon_conventions(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    bones = obj.data.bones
    assert obj.name == "SMPLX-neutral" and obj.type == "ARMATURE"
    assert sorted(b.name for b in bones) == sorted(("root",) + JOINT_NAMES)
    assert "left_eye_smplhf" in bones and "left_eye" not in bones
    assert bones["pelvis"].parent.name == "root" and bones["root"].parent is None
    for j, name in enumerate(JOINT_NAMES):
        if PARENTS[j] >= 0:
            assert bones[name].parent.name == JOINT_NAMES[PARENTS[j]]
    for b in bones:  # +Z bones, length 0.1, roll 0: matrix_local == the model->Blender axis map
        np.testing.assert_allclose(np.array(b.matrix_local)[:3, :3], BLENDER_FROM_MODEL, atol=1e-7)
        assert b.length == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_allclose(np.array(obj.matrix_world), np.eye(4))
    rest = neutral_skeleton().rest_positions()
    heads = np.array([bones[n].head_local[:] for n in JOINT_NAMES])
    np.testing.assert_allclose(heads, points_to_blender(rest), atol=1e-6)
    assert all(pb.rotation_mode == "QUATERNION" for pb in obj.pose.bones)
    assert bpy.context.view_layer.objects.active == obj


def test_meshcapade_neutral_rig_is_centimetre_plus_y_and_stands_where_mpi_stands(empty_blend):
    mpi = create_neutral_rig(empty_blend, name="mpi", naming="mpi")
    mc = create_neutral_rig(empty_blend, name="mc", naming="meshcapade")
    bones = mc.data.bones
    assert "left_eye" in bones and "right_eye" in bones and "left_eye_smplhf" not in bones
    for b in bones:
        np.testing.assert_allclose(np.array(b.matrix_local)[:3, :3], np.eye(3), atol=1e-7)
        assert b.length == pytest.approx(10.0, abs=1e-4)
    rest = neutral_skeleton().rest_positions()
    heads = np.array([bones[n if "eye" not in n else n.replace("_smplhf", "")].head_local[:]
                      for n in JOINT_NAMES])
    np.testing.assert_allclose(heads, rest * 100.0, atol=1e-4)  # centimetres, Y-up
    assert tuple(mc.scale) == pytest.approx((0.01, 0.01, 0.01))
    assert tuple(mc.rotation_euler) == pytest.approx((math.pi / 2, 0.0, 0.0))
    mpi_names = ["root"] + list(JOINT_NAMES)
    mc_names = [n.replace("_smplhf", "") for n in mpi_names]
    np.testing.assert_allclose(_world_heads(mc, mc_names), _world_heads(mpi, mpi_names), atol=1e-6)


@pytest.mark.parametrize("naming", ["mpi", "meshcapade"])
def test_detect_rig_reports_variant_units_root_and_extras(empty_blend, naming):
    obj = create_neutral_rig(empty_blend, naming=naming, extra_bones=EXAMPLE_EXTRA_BONES,
                             shuffle_seed=3)
    info = detect_rig(obj)
    assert info.variant == naming
    assert info.root_bone == "root" and info.has_root_bone and info.pelvis_ancestors == ("root",)
    assert sorted(info.extra_bones) == sorted(n for n, _ in EXAMPLE_EXTRA_BONES)
    assert info.missing_optional == ()
    assert set(info.bone_names) == set(JOINT_NAMES)
    eye = "left_eye_smplhf" if naming == "mpi" else "left_eye"
    assert info.bone_names["left_eye_smplhf"] == eye
    if naming == "mpi":
        assert info.bone_axis == "+Z" and info.unit_scale == pytest.approx(1.0)
        np.testing.assert_array_equal(info.armature_to_model, MODEL_FROM_BLENDER)
    else:
        assert info.bone_axis == "+Y" and info.unit_scale == pytest.approx(0.01)
        np.testing.assert_array_equal(info.armature_to_model, np.eye(3))
    # The rest pose read back is the skeleton the rig was built from (bone order shuffled).
    np.testing.assert_allclose(rig_skeleton(obj, info).offsets, neutral_skeleton().offsets, atol=2e-7)


def test_detect_rig_without_root_bone_with_prefix_and_missing_fingers(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi", root_bone=False,
                             omit_joints=("jaw", "left_thumb1", "right_pinky2"))
    for b in obj.data.bones:
        b.name = "SMPLX_" + b.name
    info = detect_rig(obj)
    assert info.root_bone is None and info.pelvis_ancestors == ()
    assert info.prefix == "smplx_" and info.bone_names["pelvis"] == "SMPLX_pelvis"
    assert set(info.missing_optional) == {"jaw", "left_thumb1", "left_thumb2", "left_thumb3",
                                          "right_pinky2", "right_pinky3"}


def test_scene_unit_scale_is_part_of_the_unit_scale(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="meshcapade")
    empty_blend.unit_settings.scale_length = 0.5
    info = detect_rig(obj)
    assert info.scene_unit_scale == pytest.approx(0.5)
    assert info.unit_scale == pytest.approx(0.005)


def _chain_armature(scene):
    arm = bpy.data.armatures.new("chain")
    obj = bpy.data.objects.new("chain", arm)
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for i, name in enumerate(("Bone", "Bone.001", "Bone.002")):
        eb = arm.edit_bones.new(name)
        eb.head, eb.tail = (0, 0, i), (0, 0, i + 1)
        eb.parent = parent
        parent = eb
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def test_non_smplx_armature_gives_a_clear_error(empty_blend):
    obj = _chain_armature(empty_blend)
    with pytest.raises(NotSmplxRigError) as err:
        detect_rig(obj)
    msg = str(err.value)
    assert "'chain' is not an SMPL-X rig" in msg
    assert f"{len(REQUIRED_JOINTS)} of the {len(REQUIRED_JOINTS)} required bones are missing" in msg
    for joint in REQUIRED_JOINTS:  # every missing bone is named
        assert joint in msg
    assert "left_eye_smplhf/left_eye" in msg
    assert "An SMPL-X rig needs bones named after the SMPL-X joints" in msg
    assert not is_smplx_armature(obj)


def test_partly_smplx_armature_lists_only_the_missing_bones(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi", omit_joints=("left_index1", "right_eye_smplhf"))
    with pytest.raises(NotSmplxRigError) as err:
        detect_rig(obj)
    msg = str(err.value)
    assert "2 of the 28 required bones are missing: right_eye_smplhf/right_eye, left_index1." in msg


def test_mesh_object_is_rejected_and_find_smplx_armature_follows_the_parent(empty_blend):
    rig_obj = create_neutral_rig(empty_blend, naming="mpi")
    mesh = bpy.data.objects.new("SMPLX-mesh-neutral", bpy.data.meshes.new("m"))
    empty_blend.collection.objects.link(mesh)
    mesh.parent = rig_obj
    with pytest.raises(NotSmplxRigError, match="is a MESH object, not an armature"):
        detect_rig(mesh)
    chain = _chain_armature(empty_blend)
    bpy.context.view_layer.objects.active = mesh
    assert find_smplx_armature() == rig_obj
    bpy.context.view_layer.objects.active = chain
    assert find_smplx_armature() == rig_obj  # falls back to the scene's SMPL-X armature
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    assert find_smplx_armature(objects=[chain]) is None  # only the given objects are searched
    rig_obj.select_set(True)
    assert find_smplx_armature(objects=[chain]) == rig_obj  # ... after the selection


def test_find_smplx_armature_returns_none_without_one(empty_blend):
    chain = _chain_armature(empty_blend)
    bpy.context.view_layer.objects.active = chain
    assert find_smplx_armature() is None


def test_wrong_hierarchy_and_non_uniform_scale_are_explained(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    obj.data.edit_bones["left_collar"].parent = obj.data.edit_bones["neck"]
    bpy.ops.object.mode_set(mode="OBJECT")
    with pytest.raises(RigError, match="'left_collar' is parented to 'neck' instead of 'spine3'"):
        detect_rig(obj)
    other = create_neutral_rig(empty_blend, name="scaled", naming="mpi")
    other.scale = (1.0, 2.0, 1.0)
    with pytest.raises(RigError, match="non-uniform world scale"):
        detect_rig(other)


def test_bones_that_do_not_inherit_and_edit_mode_are_refused(empty_blend):
    obj = create_neutral_rig(empty_blend, naming="mpi")
    obj.data.bones["left_elbow"].use_inherit_rotation = False
    with pytest.raises(RigError, match="'left_elbow' does not fully inherit"):
        detect_rig(obj)
    obj.data.bones["left_elbow"].use_inherit_rotation = True
    detect_rig(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    with pytest.raises(RigError, match="is in Edit Mode"):
        detect_rig(obj)
    bpy.ops.object.mode_set(mode="OBJECT")
