"""The panel tells the truth and exports what an animator keeps (issue 13): greyed guidance values are what
the run uses, every property explains itself, the instruction menu, recent instructions, foot clean-up,
short result labels, Edit from Source, redraws while an edit runs, File > Export with the mesh through
Blender's own USD exporter, and output files that honour the umask."""
from __future__ import annotations

import json
import os
import shutil
import types
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import operators  # noqa: E402
from motionrefit_addon.blender.action_io import read_action  # noqa: E402
from motionrefit_addon.blender.edited_action import edit_metadata  # noqa: E402
from tests.ui.test_blender_ui import called, check_layout_calls, draw_panel, run_edit  # noqa: E402


def greyed_values(layout) -> dict[str, float]:
    """``{label: value}`` of the greyed value rows the panel drew (a label followed by its value label)."""
    texts = [kw.get("text", "") for _, kw in called(layout, "label")]
    return {name: float(texts[i + 1]) for i, name in enumerate(texts[:-1])
            if name in ("Guidance", "Coordinator", "Root Guidance")}


# -- greyed values are what the run uses ------------------------------------------------------

@pytest.mark.parametrize("model", ["shipped", "other folder"])
def test_greyed_guidance_is_what_the_run_stores(rig_with_action, tiny_weights, tmp_path, monkeypatch, model):
    obj, _ = rig_with_action
    scene = bpy.context.scene
    scene.motionrefit.use_custom_sampler = False
    scene.motionrefit.guidance, scene.motionrefit.coordinator_strength = 7.5, 3.25   # must not be what runs
    if model == "other folder":      # the add-on preference's Model Folder (no add-on system in tests: patched)
        folder = tmp_path / "weights"
        shutil.copytree(tiny_weights, folder)
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["sampler_defaults"].update(guidance=1.25, coordinator_strength=0.3, root_guidance=0.5, steps=3)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        monkeypatch.setattr(operators, "_weights_folder", lambda _context: str(folder))
    layout = draw_panel()
    shown = greyed_values(layout)
    assert set(shown) == {"Guidance", "Coordinator", "Root Guidance"}
    check_layout_calls(layout)
    scene.motionrefit.instruction, scene.motionrefit.quality = "raise the left arm higher", "DRAFT"
    assert bpy.ops.motionrefit.edit() == {"FINISHED"}
    stored = edit_metadata(obj.animation_data.action)["settings"]
    assert shown["Guidance"] == pytest.approx(stored["guidance"], abs=1e-9)
    assert shown["Coordinator"] == pytest.approx(stored["coordinator_strength"], abs=1e-9)
    assert shown["Root Guidance"] == pytest.approx(stored.get("root_guidance", stored["guidance"]), abs=1e-9)
    if model == "shipped":           # the case: the panel used to show 2.50 / 1.00 for a 2.0 / 0.0 run
        manifest = json.loads((Path(operators.__file__).parents[1] / "weights" / "manifest.json").read_text())
        assert shown["Guidance"] == manifest["sampler_defaults"]["guidance"]
    else:
        assert (shown["Guidance"], shown["Coordinator"], shown["Root Guidance"]) == (1.25, 0.3, 0.5)

    # Custom Guidance on: the fields, and "Model Defaults" copies the model's values into them.
    scene.motionrefit.use_custom_sampler = True
    layout = draw_panel()
    assert {"guidance", "coordinator_strength"} <= {a[1] for a, _ in called(layout, "prop")}
    assert set(greyed_values(layout)) == {"Root Guidance"}
    assert bpy.ops.motionrefit.guidance_from_model() == {"FINISHED"}
    assert (scene.motionrefit.guidance, scene.motionrefit.coordinator_strength) == pytest.approx(
        (stored["guidance"], stored["coordinator_strength"]))


def test_unreadable_model_is_shown_not_raised(rig_with_action, tmp_path, monkeypatch):
    monkeypatch.setattr(operators, "_weights_folder", lambda _context: str(tmp_path / "nowhere"))
    layout = draw_panel()
    assert greyed_values(layout) == {}
    assert any("Model defaults unknown" in kw.get("text", "") and kw.get("icon") == "ERROR"
               for _, kw in called(layout, "label"))


# -- every property explains itself -----------------------------------------------------------

def _registered_rna_structs():
    from motionrefit_addon.blender import registration
    for cls in registration.CLASSES:
        if issubclass(cls, bpy.types.Operator):
            category, name = cls.bl_idname.split(".")
            yield cls.__name__, getattr(getattr(bpy.ops, category), name).get_rna_type()
        elif issubclass(cls, (bpy.types.PropertyGroup, bpy.types.AddonPreferences)):
            yield cls.__name__, cls.bl_rna


def test_every_motionrefit_property_has_a_description(registered_addon):
    seen, empty = set(), []
    for owner, rna in _registered_rna_structs():
        inherited = set(rna.base.properties.keys()) if rna.base is not None else set()
        for prop in rna.properties:
            if prop.identifier == "rna_type" or prop.identifier in inherited:   # Blender's own (bl_idname)
                continue
            seen.add(f"{owner}.{prop.identifier}")
            if not prop.description.strip():
                empty.append(f"{owner}.{prop.identifier}")
            if prop.type == "ENUM":
                empty += [f"{owner}.{prop.identifier}[{item.identifier}]" for item in prop.enum_items
                          if not item.description.strip()]
    assert empty == [], f"properties without a description: {empty}"
    assert {"MOTIONREFIT_PG_settings.quality", "MOTIONREFIT_PG_settings.frame_mode",   # the two the issue names
            "MOTIONREFIT_PG_runtime.progress", "MOTIONREFIT_AP_preferences.weights_folder",
            "MOTIONREFIT_OT_edit.from_source", "MOTIONREFIT_OT_export_usd.include_mesh"} <= seen
    from motionrefit_addon.blender import registration
    for cls in registration.CLASSES:       # operators and menus say what they do too (the tooltip)
        if issubclass(cls, (bpy.types.Operator, bpy.types.Menu)):
            assert (getattr(cls, "bl_description", "") or cls.__doc__ or "").strip(), cls.__name__


# -- the instruction field and its menu ---------------------------------------------------------

def test_instruction_placeholder_and_example_menu(rig_with_action):
    from motionrefit_addon.blender import compat, ui
    from motionrefit_addon.blender.examples import EXAMPLES_FILE, example_groups
    layout = draw_panel()
    (kwargs,) = [kw for a, kw in called(layout, "prop") if a[1] == "instruction"]
    assert compat.PROP_HAS_PLACEHOLDER == ("placeholder" in
                                            bpy.types.UILayout.bl_rna.functions["prop"].parameters.keys())
    assert kwargs.get("placeholder") == (ui.INSTRUCTION_PLACEHOLDER if compat.PROP_HAS_PLACEHOLDER else None)
    assert ("MOTIONREFIT_MT_instructions",) in [a for a, _ in called(layout, "menu")]

    menu = mock.MagicMock()
    ui.MOTIONREFIT_MT_instructions.draw(types.SimpleNamespace(layout=menu), bpy.context)
    assert [a[0] for a, _ in called(menu, "menu")] == [m.bl_idname for m in ui.EXAMPLE_MENUS]
    check_layout_calls(menu)
    shipped = json.loads(EXAMPLES_FILE.read_text())["groups"]
    assert [(g["kind"], g["label"], tuple(g["examples"])) for g in shipped] == list(example_groups())
    for cls, group in zip(ui.EXAMPLE_MENUS, shipped):
        assert (cls.kind, cls.bl_label) == (group["kind"], group["label"])
        sub = mock.MagicMock()
        cls.draw(types.SimpleNamespace(layout=sub, kind=cls.kind), bpy.context)
        items = called(sub, "operator")
        assert [kw["text"] for _, kw in items] == group["examples"]
        assert {a for a, _ in items} == {("motionrefit.set_instruction",)}
    assert bpy.ops.motionrefit.set_instruction(text="  walk like  an old man ") == {"FINISHED"}
    assert bpy.context.scene.motionrefit.instruction == "walk like an old man"


def test_recent_instructions_are_kept_across_files(rig_with_action, tiny_weights):
    from motionrefit_addon.blender import examples, ui
    path = examples.recent_file()
    path.unlink(missing_ok=True)
    assert examples.recent_instructions() == []
    assert Path(os.environ["BLENDER_USER_RESOURCES"]) in path.parents     # the test profile, not a real one
    run_edit(tiny_weights, instruction="raise the left arm")
    with pytest.raises(RuntimeError):                         # a failed edit is not remembered
        run_edit(tiny_weights, instruction="kick", frame_mode="RANGE", frame_start=500, frame_end=600)
    bpy.context.scene.motionrefit.frame_mode = "ACTION"
    run_edit(tiny_weights, instruction="wave  your right hand")
    run_edit(tiny_weights, instruction="raise the left arm")  # a repeat moves to the top
    assert examples.recent_instructions() == ["raise the left arm", "wave your right hand"]
    bpy.ops.wm.read_homefile(use_empty=True)                  # another file: the list stays
    assert examples.recent_instructions() == ["raise the left arm", "wave your right hand"]
    for i in range(12):
        examples.remember_instruction(f"instruction {i}")
    recent = examples.recent_instructions()
    assert len(recent) == examples.MAX_RECENT and recent[0] == "instruction 11"
    menu = mock.MagicMock()
    ui.MOTIONREFIT_MT_instructions.draw(types.SimpleNamespace(layout=menu), bpy.context)
    assert [kw["text"] for _, kw in called(menu, "operator")] == recent
    path.write_text("{ not json")
    assert examples.recent_instructions() == []               # a damaged file reads as none
    path.unlink()


# -- foot clean-up and result messages ------------------------------------------------------------

def test_clean_feet_toggle_reaches_the_run(rig_with_action, tiny_weights):
    obj, _ = rig_with_action
    assert bpy.context.scene.motionrefit.clean_feet            # on by default, like the command line
    run_edit(tiny_weights, instruction="kick", seed=4, clean_feet=False)
    assert edit_metadata(obj.animation_data.action)["settings"]["clean_feet"] is False
    bpy.ops.motionrefit.restore_source()
    run_edit(tiny_weights, instruction="kick", seed=4, clean_feet=True)
    assert edit_metadata(obj.animation_data.action)["settings"]["clean_feet"] is True


#: Text width that shows in a sidebar label at the default width and UI scale: the part of "Created
#: 'demo_walk | raise the left arm higher' in 1.2 s" Blender showed ("Created 'demo_w...arm higher'").
SIDEBAR_TEXT_PX = 160


def text_px(text: str) -> float:
    import blf
    blf.size(0, 11)                      # the UI's text size (UI_DEFAULT_TEXT_POINTS) at scale 1
    return blf.dimensions(0, text)[0]


def test_result_messages_fit_the_sidebar(rig_with_action, tiny_weights):
    from motionrefit_addon.blender.operators import short_label
    assert text_px("Created 'demo_w...arm higher'") <= SIDEBAR_TEXT_PX < text_px(
        "Created 'demo_walk | raise the left arm higher' in 1.2 s")
    obj, _ = rig_with_action
    obj.animation_data.action.name = "demo_walk_source_take_3"
    run_edit(tiny_weights, instruction="raise the left arm higher while walking")
    rt = bpy.context.window_manager.motionrefit_runtime
    name = obj.animation_data.action.name
    assert name in rt.last_message and rt.last_label.startswith("Edit created")
    (args, kwargs), = [(a, kw) for a, kw in called(draw_panel(), "operator") if a == ("motionrefit.show_result",)]
    assert kwargs["text"] == rt.last_label and kwargs["icon"] == "CHECKMARK" and kwargs["emboss"] is False
    assert bpy.types.MOTIONREFIT_OT_show_result.description(bpy.context, None) == rt.last_message   # tooltip
    assert bpy.ops.motionrefit.show_result() == {"FINISHED"}
    with pytest.raises(RuntimeError):
        run_edit(tiny_weights, frame_mode="RANGE", frame_start=500, frame_end=600)
    assert rt.last_message_is_error and "500..600" in rt.last_message and "clip" in rt.last_message
    assert rt.last_label.endswith("\u2026")
    assert text_px(rt.last_label) <= SIDEBAR_TEXT_PX
    for label in ("Edit created (123.4 s)", "Cancelled: nothing changed",
                  short_label("Select an SMPL-X armature first (the active object is not an armature)"),
                  short_label("the armature 'SMPLX-neutral' was removed or renamed during the edit")):
        assert text_px(label) <= SIDEBAR_TEXT_PX, label
    assert short_label("a short one") == "a short one"
    assert short_label("word " * 20) == "word word word word word\u2026"
    assert short_label("W" * 40).endswith("W\u2026") and text_px(short_label("W" * 40)) <= SIDEBAR_TEXT_PX


# -- Edit from Source -------------------------------------------------------------------------------

def test_edit_from_source_replaces_instead_of_chaining(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    run_edit(tiny_weights, instruction="raise the left arm")
    first = obj.animation_data.action
    assert edit_metadata(first)["source_kind"] == "action"
    draw = draw_panel()
    assert any(a == ("motionrefit.edit",) and kw.get("text") == "Edit from Source"
               for a, kw in called(draw, "operator"))
    bpy.context.scene.motionrefit.seed = 3
    assert bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights), from_source=True) == {"FINISHED"}
    redo = obj.animation_data.action
    meta = edit_metadata(redo)
    assert meta["source_action"] == "Walk" and meta["previous_action"] == first.name
    assert meta["settings"]["seed"] == 3 and redo.name.startswith("Walk | raise the left arm")
    # the same as editing the source directly with these settings (not an edit of the edit)
    obj.animation_data.action = source
    run_edit(tiny_weights, instruction="raise the left arm", seed=3)
    direct = obj.animation_data.action
    np.testing.assert_array_equal(read_action(obj, redo).rotations, read_action(obj, direct).rotations)
    # chaining still exists with Edit; Edit from Source on a non-edit or a lost source says why
    obj.animation_data.action = source
    with pytest.raises(RuntimeError, match="is not a MotionReFit edit"):
        bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights), from_source=True)
    obj.animation_data.action = redo
    source.name = "Walk renamed"
    with pytest.raises(RuntimeError, match="no longer exists"):
        bpy.ops.motionrefit.edit(weights_folder=str(tiny_weights), from_source=True)
    assert obj.animation_data.action == redo


# -- progress redraws ---------------------------------------------------------------------------------

def test_progress_redraws_every_editor_of_the_animation_and_the_status_bar(rig_with_action):
    from bl_ui.space_statusbar import STATUSBAR_HT_header
    from motionrefit_addon.blender import status
    window = bpy.context.window_manager.windows[0]
    areas = list(window.screen.areas)
    wanted = ["GRAPH_EDITOR", "NLA_EDITOR", "PROPERTIES", "OUTLINER"]
    for area, kind in zip(areas, wanted):
        area.type = kind
    areas[-1].type = "DOPESHEET_EDITOR"
    areas[-1].ui_type = "TIMELINE"
    redrawn = operators.areas_to_redraw(bpy.context)
    assert sorted(a.type for a in redrawn) == ["DOPESHEET_EDITOR", "GRAPH_EDITOR", "NLA_EDITOR", "PROPERTIES"]
    areas[0].type = "VIEW_3D"
    assert "VIEW_3D" in {a.type for a in operators.areas_to_redraw(bpy.context)}

    original = STATUSBAR_HT_header.draw
    rt = bpy.context.window_manager.motionrefit_runtime
    try:
        rt.running, rt.progress, rt.status = True, 0.25, "Denoising 25 %"
        status.show_progress(bpy.context, True)
        assert STATUSBAR_HT_header.draw is status.draw_status_progress
        header = types.SimpleNamespace(layout=mock.MagicMock())
        with mock.patch.object(STATUSBAR_HT_header, "_draw_orig") as usual:
            status.draw_status_progress(header, bpy.context)
        assert called(header.layout, "progress") == [((), {"factor": pytest.approx(0.25), "type": "BAR",
                                                          "text": "MotionReFit: Denoising 25 %"})]
        usual.assert_called_once()                                # the status bar's own content is still drawn
    finally:
        rt.running = False
        status.show_progress(bpy.context, False)
    assert STATUSBAR_HT_header.draw is original
    status.show_progress(bpy.context, True)          # an add-on disabled mid-edit puts the status bar back
    status.remove()
    assert STATUSBAR_HT_header.draw is original


# -- export ---------------------------------------------------------------------------------------------

def test_file_export_menu_entry(registered_addon):
    funcs = bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    assert operators.menu_export in funcs
    menu = mock.MagicMock()
    operators.menu_export(types.SimpleNamespace(layout=menu), bpy.context)
    (args, kwargs), = called(menu, "operator")
    assert args == ("motionrefit.export_usd",) and "MotionReFit USD" in kwargs["text"]
    registered_addon.unregister()
    try:
        assert operators.menu_export not in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    finally:
        registered_addon.register()


def skinned_mesh(obj):
    """A box skinned to the rig's pelvis and left wrist, parented to it."""
    bpy.ops.mesh.primitive_cube_add(size=0.2)
    cube = bpy.context.active_object
    cube.parent = obj
    cube.modifiers.new("Armature", "ARMATURE").object = obj
    for joint, verts in (("pelvis", range(4)), ("left_wrist", range(4, 8))):
        bone = next(b.name for b in obj.data.bones if b.name.endswith(joint))
        cube.vertex_groups.new(name=bone).add(list(verts), 1.0, "REPLACE")
    bpy.context.view_layer.objects.active = obj
    return cube


@pytest.mark.parametrize("up_axis", ["Z", "Y"])
def test_export_with_the_mesh(rig_with_action, tmp_path, up_axis):
    from pxr import Usd, UsdGeom, UsdSkel
    obj, _ = rig_with_action
    with pytest.raises(RuntimeError, match="no mesh"):
        bpy.ops.motionrefit.export_usd(filepath=str(tmp_path / "x.usdc"), include_mesh=True)
    cube = skinned_mesh(obj)
    cube.select_set(True)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end, scene.frame_current = 5, 9, 7
    path = tmp_path / "with_mesh.usdc"
    assert bpy.ops.motionrefit.export_usd(filepath=str(path), include_mesh=True, up_axis=up_axis) == {"FINISHED"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["with_mesh.usdc"]        # no temporary file left
    assert (scene.frame_start, scene.frame_end, scene.frame_current) == (5, 9, 7)  # the scene as it was
    assert cube.select_get() and not obj.select_get() and bpy.context.view_layer.objects.active == obj
    if up_axis == "Z":      # a second export to the same file in this session writes the mesh as it is now
        cube.data.vertices[0].co.x += 1.0
        assert bpy.ops.motionrefit.export_usd(filepath=str(path), include_mesh=True) == {"FINISHED"}
        again = Usd.Stage.Open(str(path))
        points = next(UsdGeom.Mesh(p) for p in again.Traverse() if p.IsA(UsdGeom.Mesh)).GetPointsAttr().Get()
        assert max(float(p[0]) for p in points) == pytest.approx(0.9, abs=1e-5)     # was 0.1 (a 0.2 m box)
        del again

    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == up_axis
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == 1 and str(meshes[0].GetPath()).startswith("/MotionReFit/Mesh/Blender/")
    bound = UsdSkel.BindingAPI(meshes[0]).GetSkeletonRel().GetTargets()
    skels = {str(p.GetPath()): UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)}
    assert len(skels) == 2 and str(bound[0]) in skels              # Blender's skeleton, inside this file
    ours = next(s for k, s in skels.items() if not k.startswith("/MotionReFit/Mesh"))
    blenders = skels[str(bound[0])]
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(bound[0]).GetParent())
    cache.Populate(root, Usd.TraverseInstanceProxies())
    assert cache.GetSkinningQuery(meshes[0]).HasJointInfluences()
    # Blender's skeleton (bone names) and ours (SMPL-X joints) put every joint at the same place at every frame.
    from motionrefit_addon.core.skeleton import JOINT_NAMES
    ours_tokens = [str(t).rsplit("/", 1)[-1] for t in ours.GetJointsAttr().Get()]
    theirs_tokens = [str(t).rsplit("/", 1)[-1] for t in blenders.GetJointsAttr().Get()]
    pairs = [(ours_tokens.index(j), next(k for k, t in enumerate(theirs_tokens) if t.endswith(j))) for j in JOINT_NAMES]
    worst = max(float(np.abs(_world_joints(ours, f)[[i for i, _ in pairs]]
                             - _world_joints(blenders, f)[[k for _, k in pairs]]).max()) for f in (1, 17, 30, 45, 60))
    print(f"mesh export ({up_axis} up, Blender {bpy.app.version_string}): skeletons agree to {worst:.1e} m")
    assert worst < 1e-4


def _world_joints(skel, frame):
    """``(J, 3)`` world joint positions of a UsdSkel skeleton at ``frame``."""
    from pxr import Usd, UsdSkel
    query = UsdSkel.Cache().GetSkelQuery(skel)
    xf = np.array([np.array(m) for m in query.ComputeJointSkelTransforms(Usd.TimeCode(frame))])
    world = np.array(skel.ComputeLocalToWorldTransform(Usd.TimeCode(frame)))
    return xf[:, 3, :3] @ world[:3, :3] + world[3, :3]


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_outputs_honour_the_umask(rig_with_action, tmp_path, umask):
    """.blend, .usd* (with and without the mesh), .npz and .bvh all get 0666 & ~umask, like any program's files."""
    from motionrefit_addon.blender.blend_io import save_blend_atomic
    from motionrefit_addon.io.formats import write_clip
    obj, action = rig_with_action
    skinned_mesh(obj)
    clip = read_action(obj, action)
    old = os.umask(umask)
    try:
        written = [write_clip(clip, tmp_path / f"clip{ext}") for ext in (".npz", ".bvh", ".usda", ".usdc")]
        written.append(save_blend_atomic(tmp_path / "shot.blend"))
        bpy.ops.motionrefit.export_usd(filepath=str(tmp_path / "mesh.usdc"), include_mesh=True)
        written.append(tmp_path / "mesh.usdc")
    finally:
        os.umask(old)
    modes = {p.name: oct(p.stat().st_mode & 0o777) for p in written}
    assert modes == {p.name: oct(0o666 & ~umask) for p in written}


def test_rig_meshes_are_children_or_deformed_by_the_rig(rig_with_action):
    from motionrefit_addon.blender.usd_mesh import rig_meshes
    obj, _ = rig_with_action
    child = skinned_mesh(obj)
    bpy.ops.mesh.primitive_plane_add()
    deformed = bpy.context.active_object                       # not parented, only an Armature modifier
    deformed.modifiers.new("Armature", "ARMATURE").object = obj
    bpy.ops.mesh.primitive_plane_add()
    unrelated = bpy.context.active_object
    elsewhere = bpy.data.objects.new("Elsewhere", bpy.data.meshes.new("Elsewhere"))   # in no view layer
    elsewhere.parent = obj
    assert rig_meshes(obj, bpy.context.view_layer) == sorted([child, deformed], key=lambda o: o.name)
    assert unrelated not in rig_meshes(obj)
