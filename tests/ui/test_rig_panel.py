"""The panel on rigs that are not SMPL-X, in real Blender with the add-on registered: the Edit button
edits a Mixamo / BVH-imported / Rigify armature onto its own bones (Rigify: its FK controls), is
disabled with a one-line reason on rigs it cannot edit, and the Rig Mapping sub-panel completes a rig
detection cannot, with presets the command line and batch read too."""
from __future__ import annotations

import json
import types
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import compat  # noqa: E402
from motionrefit_addon.blender.edited_action import edit_metadata  # noqa: E402
from motionrefit_addon.blender.rig_retarget import read_rig_action, rig_motion  # noqa: E402
from motionrefit_addon.blender.rig_support import rig_support  # noqa: E402
from tests.blender.test_rig_retarget import (bone_angles_deg, evaluated_joints, key_rigify_fk_motion,  # noqa: E402,F401
                                             make_rig, rigify_file, walk_bvh)

RENAMED = {"UpperLeg_L": "Oberschenkel_L", "LowerLeg_L": "Unterschenkel_L", "Hand_R": "Handgelenk_R"}


@pytest.fixture
def scene(empty_scene):
    empty_scene.motionrefit.instruction = "raise the left arm"
    yield empty_scene


def draw_mapping_panel():
    from motionrefit_addon.blender.rig_mapping_ui import MOTIONREFIT_PT_rig_mapping
    layout = mock.MagicMock()
    MOTIONREFIT_PT_rig_mapping.draw(types.SimpleNamespace(layout=layout), bpy.context)
    return layout


def called(layout, method: str) -> list:
    return [(c.args, c.kwargs) for c in layout.mock_calls if c[0].split(".")[-1] == method]


def poll_message(error: RuntimeError) -> str:
    return str(error).split("poll()", 1)[-1].strip()


def test_edit_on_a_mixamo_rig_keys_its_own_bones(scene, walk_bvh, tmp_path, tiny_weights):
    obj = make_rig("mixamo", walk_bvh, tmp_path)
    bpy.context.view_layer.objects.active = obj
    source = compat.assigned_action(obj)
    support = rig_support(obj)
    assert support.kind == "humanoid" and support.writer == "bones" and support.label() == "Mixamo: 21/22 joints"  # no spine2 bone
    assert bpy.ops.motionrefit.edit.poll()
    assert bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights)) == {"FINISHED"}
    edited = compat.assigned_action(obj)
    assert edited is not source and edited.name == f"{source.name} | raise the left arm"
    assert edit_metadata(edited)["object"] == obj.name and source.use_fake_user
    clip, state = read_rig_action(obj, source)
    new = rig_motion(obj, state.match, edited, (int(clip.frame_numbers[0]), int(clip.frame_numbers[-1])))
    angles = bone_angles_deg(new.basis_rot, state.motion.basis_rot)
    assert angles[:, state.motion.index("mixamorig:LeftArm")].max() > 1.0      # the edit is on the rig's bones
    assert angles[:, state.motion.index("mixamorig:HeadTop_End")].max() < 1e-4  # the unmapped bone: its own keys
    paths = {fc.data_path for fc in compat.action_fcurves(edited, obj)}
    old = {fc.data_path for fc in compat.action_fcurves(source, obj)}  # (joint_Root's curves outlive the bone)
    assert {p.split('"')[1] for p in paths} <= {b.name for b in obj.data.bones} | {p.split('"')[1] for p in old}
    assert any("mixamorig:LeftArm" in p for p in paths)


def test_edit_on_a_rigify_rig_keys_its_fk_controls(scene, rigify_file, tiny_weights):
    bpy.ops.wm.open_mainfile(filepath=str(rigify_file))
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    rig = bpy.data.objects["rig"]
    key_rigify_fk_motion(rig)
    bpy.context.view_layer.objects.active = rig
    assert rig_support(rig).writer == "rigify_fk"
    # the unanimated meta-rig is a humanoid too, but it has no action: Edit says so
    metarig = bpy.data.objects["metarig"]
    assert rig_support(metarig).kind == "humanoid"
    source = compat.assigned_action(rig)
    clip, state = read_rig_action(rig)
    before = evaluated_joints(rig, state, clip.frame_numbers)
    bpy.context.scene.motionrefit.quality = "DRAFT"
    assert bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights)) == {"FINISHED"}
    edited = compat.assigned_action(rig)
    assert edited is not source
    paths = {fc.data_path for fc in compat.action_fcurves(edited, rig)}
    assert 'pose.bones["upper_arm_fk.L"].rotation_quaternion' in paths
    assert not any(p.startswith('pose.bones["ORG-') for p in paths)
    after = evaluated_joints(rig, state, clip.frame_numbers)
    assert np.abs(after - before).max() > 0.01


def test_edit_is_disabled_with_a_reason(scene):
    # a chain of bones is not a humanoid
    arm = bpy.data.armatures.new("Tail")
    obj = bpy.data.objects.new("Tail", arm)
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for i in range(5):
        b = arm.edit_bones.new(f"tail.{i:03d}")
        b.head, b.tail, b.parent = (0, i, 1), (0, i + 1, 1), parent
        parent = b
    bpy.ops.object.mode_set(mode="OBJECT")
    assert not bpy.ops.motionrefit.edit.poll()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.motionrefit.edit()
    assert poll_message(err.value) == "Not a humanoid rig: 21 of 21 joints unmatched \u2014 set them under Rig Mapping"
    assert rig_support(obj).reason == poll_message(err.value)
    labels = [kw.get("text", "") for _, kw in called(draw_mapping_panel(), "label")]
    assert labels[0] == poll_message(err.value)


def test_constraint_driven_rig_is_refused(scene, walk_bvh, tmp_path):
    obj = make_rig("mixamo", walk_bvh, tmp_path)
    bpy.context.view_layer.objects.active = obj
    ik = obj.pose.bones["mixamorig:LeftForeArm"].constraints.new("IK")
    ik.chain_count = 2
    support = rig_support(obj)
    assert not support.supported and "follow constraints" in support.reason and "bake" in support.reason
    with pytest.raises(RuntimeError, match="follow constraints"):
        bpy.ops.motionrefit.edit()
    ik.mute = True  # a muted constraint drives nothing
    assert rig_support(obj).supported


def test_rig_mapping_panel_completes_a_rig_and_saves_a_preset(scene, walk_bvh, tmp_path, tiny_weights):
    from motionrefit_addon.blender.rig_mapping_ui import preset_folder
    obj = make_rig("bandai_bvh", walk_bvh, tmp_path)
    bpy.context.view_layer.objects.active = obj
    for old, new in RENAMED.items():
        obj.data.bones[old].name = new
    support = rig_support(obj)
    assert support.reason == ("3 of 21 joints unmatched (left_hip, left_knee, right_wrist) \u2014 set them under "
                              "Rig Mapping")
    assert not bpy.ops.motionrefit.edit.poll()
    layout = draw_mapping_panel()
    assert any(a[0] == "motionrefit.rig_mapping_edit" and kw.get("text") == "Map Missing Joints"
               for a, kw in called(layout, "operator"))
    assert bpy.ops.motionrefit.rig_mapping_edit() == {"FINISHED"}
    rows = obj.data.motionrefit_rig_mapping.joints
    # the rows without a bone get a bone picker over the armature's bones
    pickers = called(draw_mapping_panel(), "prop_search")
    assert [kw["text"] for _, kw in pickers] == ["Left hip", "Left knee", "Right wrist"]
    assert all(a[1] == "bone" and a[2] == obj.data and a[3] == "bones" for a, _ in pickers)
    by_joint = {r.joint: r for r in rows}
    by_joint["left_hip"].bone, by_joint["left_knee"].bone = "Oberschenkel_L", "Unterschenkel_L"
    assert not rig_support(obj).supported
    by_joint["right_wrist"].bone = "Handgelenk_R"
    assert rig_support(obj).supported and bpy.ops.motionrefit.edit.poll()
    assert not called(draw_mapping_panel(), "prop_search")

    # save as a preset: a rig map file like rigmaps/*.json
    preset = tmp_path / "renamed.json"
    assert bpy.ops.motionrefit.rig_mapping_save(filepath=str(preset)) == {"FINISHED"}
    data = json.loads(preset.read_text())
    assert data["joints"]["left_hip"] == ["Oberschenkel_L"] and data["joints"]["pelvis"] == ["Hips"]
    assert str(preset_folder()).startswith(str(Path(bpy.utils.resource_path("USER"))))

    # the stored mapping is what Edit uses
    assert bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights)) == {"FINISHED"}
    assert edit_metadata(compat.assigned_action(obj)) is not None

    # forget it, load the preset back
    assert bpy.ops.motionrefit.rig_mapping_clear() == {"FINISHED"}
    assert not rig_support(obj).supported
    assert bpy.ops.motionrefit.rig_mapping_load(filepath=str(preset)) == {"FINISHED"}
    assert rig_support(obj).supported and rig_support(obj).match.bones["right_wrist"] == "Handgelenk_R"


def test_cli_and_batch_use_the_preset_and_the_stored_mapping(scene, walk_bvh, tmp_path, capsys, tiny_weights):
    from motionrefit_addon.cli import run
    from motionrefit_addon.core.rigmap import save_rig_map
    obj = make_rig("bandai_bvh", walk_bvh, tmp_path)
    for old, new in RENAMED.items():
        obj.data.bones[old].name = new
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "renamed.blend"))
    names = [b.name for b in obj.data.bones]
    args = ["-i", "raise the left arm", "--weights", tiny_weights, "--steps", "1", "-q"]
    # without a mapping the CLI says what is missing and how to fix it
    rc = run(["edit", tmp_path / "renamed.blend", "-o", tmp_path / "out.blend", *args])
    err = capsys.readouterr().err
    assert rc == 1 and "3 of 21 joints unmatched" in err and "--rig-map FILE" in err
    # a preset given on the command line (a full mapping, as the panel saves it)
    from motionrefit_addon.core.rigmap import detect_rig_map, override_match
    match = override_match(detect_rig_map(names), {"left_hip": "Oberschenkel_L", "left_knee": "Unterschenkel_L",
                                                   "right_wrist": "Handgelenk_R"}, names)
    assert match.complete
    preset = save_rig_map(match.bones, tmp_path / "maps" / "renamed.json")
    rc = run(["edit", tmp_path / "renamed.blend", "-o", tmp_path / "out.blend", "--rig-map", preset, *args])
    assert rc == 0, capsys.readouterr().err
    # batch: the "rig_map" key, relative to the job file
    jobs = {"jobs": [{"input": "renamed.blend", "instruction": "raise the left arm", "output": "batch.blend",
                      "rig_map": "maps/renamed.json", "steps": 1}]}
    (tmp_path / "jobs.json").write_text(json.dumps(jobs))
    rc = run(["batch", tmp_path / "jobs.json", "--weights", tiny_weights, "-q"])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "batch.blend").is_file()
    bad = {"jobs": [{**jobs["jobs"][0], "rig_map": "maps/nothing.json", "output": "bad.blend"}]}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert run(["batch", tmp_path / "bad.json", "--weights", tiny_weights, "-q"]) != 0
    out = capsys.readouterr()
    assert "no such file, and not a rig family" in out.out + out.err
    # the mapping stored in the .blend by the panel is used with the default --rig-map auto
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "renamed.blend"))
    obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bpy.context.view_layer.objects.active = obj
    bpy.ops.motionrefit.rig_mapping_load(filepath=str(preset))
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "mapped.blend"))
    rc = run(["edit", tmp_path / "mapped.blend", "-o", tmp_path / "out2.blend", *args])
    assert rc == 0, capsys.readouterr().err
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out2.blend"))
    obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert edit_metadata(compat.assigned_action(obj))["instruction"] == "raise the left arm"
