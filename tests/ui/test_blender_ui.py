"""The add-on inside Blender: registration, panel drawing, the edit operator end to end, failure
safety, going back to the source action, USD parity and the CLI command (both Blender versions)."""
from __future__ import annotations

import types
from unittest import mock

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import compat  # noqa: E402
from motionrefit_addon.blender.action_io import read_action  # noqa: E402
from motionrefit_addon.blender.edited_action import (EDIT_PROPERTY, edit_metadata, edited_action_name,  # noqa: E402
                                                     stored_settings)
from motionrefit_addon.core.settings import EditSettings  # noqa: E402


def fcurve_snapshot(action, obj) -> dict:
    """``{(data_path, index): keyframe co (K, 2) float32}`` of every F-curve of ``action``."""
    out = {}
    for fc in compat.action_fcurves(action, obj):
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co.reshape(-1, 2)
    return out


def scene_state(obj) -> dict:
    """What a failed edit must leave exactly as it was."""
    ad = obj.animation_data
    return {"actions": sorted(a.name for a in bpy.data.actions),
            "fake_users": {a.name: a.use_fake_user for a in bpy.data.actions},
            "assigned": ad.action.name if ad and ad.action else None,
            "users": {a.name: a.users for a in bpy.data.actions}}


def run_edit(weights, **settings):
    scene = bpy.context.scene
    for key, value in settings.items():
        setattr(scene.motionrefit, key, value)
    return bpy.ops.motionrefit.edit(weights_folder=str(weights))


# -- registration ----------------------------------------------------------------------------

def test_register_unregister_cleanly(registered_addon):
    from motionrefit_addon.blender import cli_command
    assert hasattr(bpy.types, "MOTIONREFIT_OT_edit") and hasattr(bpy.types, "MOTIONREFIT_PT_edit")
    assert hasattr(bpy.types.Scene, "motionrefit") and hasattr(bpy.types.WindowManager, "motionrefit_runtime")
    assert len(cli_command._handles) == 1
    registered_addon.unregister()
    try:
        for name in ("MOTIONREFIT_OT_edit", "MOTIONREFIT_OT_export_usd", "MOTIONREFIT_OT_cancel_edit",
                     "MOTIONREFIT_OT_restore_source", "MOTIONREFIT_OT_range_from_scene", "MOTIONREFIT_PT_edit",
                     "MOTIONREFIT_PG_settings", "MOTIONREFIT_PG_runtime"):
            assert not hasattr(bpy.types, name), name
        assert not hasattr(bpy.types.Scene, "motionrefit")
        assert not hasattr(bpy.types.WindowManager, "motionrefit_runtime")
        assert cli_command._handles == []
    finally:
        registered_addon.register()
    assert hasattr(bpy.types.Scene, "motionrefit") and len(cli_command._handles) == 1


def test_register_unregister_then_exit_cleanly(tmp_path):
    """A fresh Blender that registers and unregisters the add-on exits with status 0 (Blender 4.2's
    module segfaulted at exit after registering a PropertyGroup with methods or update callbacks)."""
    import subprocess
    import sys
    from pathlib import Path
    repo = Path(__file__).resolve().parents[2]
    code = ("import os, sys; os.environ['BLENDER_USER_RESOURCES'] = sys.argv[1]; sys.path.insert(0, sys.argv[2]); "
            "import bpy, motionrefit_addon; motionrefit_addon.register(); motionrefit_addon.unregister(); "
            "motionrefit_addon.register(); motionrefit_addon.unregister(); print('registered')")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(repo)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "registered" in proc.stdout, (proc.returncode, proc.stderr[-2000:])


# -- panel -----------------------------------------------------------------------------------

def draw_panel():
    from motionrefit_addon.blender.ui import MOTIONREFIT_PT_edit
    layout = mock.MagicMock()
    MOTIONREFIT_PT_edit.draw(types.SimpleNamespace(layout=layout), bpy.context)
    return layout


def called(layout, method: str) -> list:
    """``(args, kwargs)`` of every call to ``method`` anywhere under the mock layout."""
    return [(c.args, c.kwargs) for c in layout.mock_calls if c[0].split(".")[-1] == method]


def test_panel_draws_every_state(rig_with_action, tiny_weights):
    obj, _ = rig_with_action
    layout = draw_panel()
    ops = [a[0] for a, _ in called(layout, "operator")]
    assert "motionrefit.edit" in ops and "motionrefit.export_usd" in ops
    assert "motionrefit.cancel_edit" not in ops and not called(layout, "progress")
    props = {a[1] for a, _ in called(layout, "prop")}
    assert {"instruction", "frame_mode", "seed", "quality", "use_custom_sampler", "clean_feet"} <= props
    assert not {"frame_start", "guidance", "coordinator_strength"} & props     # Custom Guidance off: greyed values
    bpy.context.scene.motionrefit.use_custom_sampler = True
    assert {"guidance", "coordinator_strength"} <= {a[1] for a, _ in called(draw_panel(), "prop")}
    bpy.context.scene.motionrefit.use_custom_sampler = False

    bpy.context.scene.motionrefit.frame_mode = "RANGE"
    rt = bpy.context.window_manager.motionrefit_runtime
    rt.running, rt.progress, rt.status = True, 0.4, "Denoising 40 %"
    rt.last_message, rt.last_message_is_error = "frame range 500..600 lies outside the clip", True
    layout = draw_panel()
    assert called(layout, "progress") == [((), {"factor": pytest.approx(0.4), "type": "BAR",
                                                "text": "Denoising 40 %"})]
    ops = [a[0] for a, _ in called(layout, "operator")]
    assert "motionrefit.cancel_edit" in ops and "motionrefit.edit" not in ops
    assert {"frame_start", "frame_end"} <= {a[1] for a, _ in called(layout, "prop")}
    assert any(a == ("motionrefit.show_result",) and kw.get("icon") == "ERROR" and "500..600" in kw.get("text", "")
               for a, kw in called(layout, "operator"))
    check_layout_calls(layout)

    rt.running, rt.last_message = False, ""
    run_edit(tiny_weights, instruction="raise the left arm", frame_mode="ACTION")
    layout = draw_panel()
    assert "motionrefit.restore_source" in [a[0] for a, _ in called(layout, "operator")]

    check_layout_calls(layout)

    bpy.context.view_layer.objects.active = None
    layout = draw_panel()
    assert any("Select an SMPL-X armature" in kw.get("text", "") for _, kw in called(layout, "label"))
    check_layout_calls(layout)


def check_layout_calls(layout) -> None:
    """What a real UILayout would reject: unknown icons, properties, operators."""
    icons = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())
    for args, _ in called(layout, "menu"):
        assert hasattr(bpy.types, args[0]), args[0]
    for method in ("label", "operator", "prop", "menu"):
        for args, kwargs in called(layout, method):
            if "icon" in kwargs:
                assert kwargs["icon"] in icons, kwargs["icon"]
            if method == "prop":
                owner, name = args[0], args[1]
                assert name in owner.bl_rna.properties, name
            if method == "operator":
                category, name = args[0].split(".")
                assert name in dir(getattr(bpy.ops, category)), args[0]


# -- the edit operator -----------------------------------------------------------------------

def test_edit_creates_new_action_and_keeps_source(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    before = fcurve_snapshot(source, obj)
    assert run_edit(tiny_weights, instruction="  raise the   left arm ", seed=5, quality="DRAFT") == {"FINISHED"}
    new = obj.animation_data.action
    assert new.name == "Walk | raise the left arm" and new != source
    meta = edit_metadata(new)
    settings = meta["settings"]                              # the EditSettings, stored whole
    assert meta["instruction"] == "raise the left arm" and settings["seed"] == 5 and settings["steps"] == 10
    assert meta["source_action"] == "Walk" and meta["previous_action"] == "Walk" and "frames" not in settings
    assert meta["model_version"] == "tiny-random-test" and meta["quality"] == "DRAFT"
    assert {"guidance", "coordinator_strength", "clean_feet", "keep_root_path"} <= set(settings)
    assert {"fps", "frame_start", "frame_count"} <= set(meta)
    assert stored_settings(new) == EditSettings.from_dict(settings) and stored_settings(new).frames is None
    assert source.use_fake_user and new.use_fake_user
    after = fcurve_snapshot(source, obj)
    assert before.keys() == after.keys()
    assert all(np.array_equal(before[k], after[k]) for k in before)   # bit-identical source
    edited = read_action(obj, new)
    original = read_action(obj, source)
    assert edited.num_frames == original.num_frames and edited.start_frame == original.start_frame
    assert not np.allclose(edited.rotations, original.rotations, atol=1e-4)   # it did edit
    rt = bpy.context.window_manager.motionrefit_runtime
    assert not rt.running and not rt.last_message_is_error and "Walk | raise the left arm" in rt.last_message


def test_a_manifest_default_reaches_the_panel(rig_with_action, tiny_weights, tmp_path):
    """The panel's Standard quality and default guidance are the manifest's sampler_defaults (the other entry
    points: tests/engine/test_settings.py::test_a_manifest_default_reaches_cli_batch_eval_and_bench)."""
    import json
    import shutil

    obj, _ = rig_with_action
    folder = tmp_path / "weights"
    shutil.copytree(tiny_weights, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["sampler_defaults"].update(steps=3, guidance=1.25)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert run_edit(folder, instruction="raise the left arm", quality="STANDARD", use_custom_sampler=False) == {"FINISHED"}
    settings = stored_settings(obj.animation_data.action)
    assert settings.steps == 3 and settings.guidance == 1.25


def test_range_edit_and_custom_sampler(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    status = run_edit(tiny_weights, instruction="wave", frame_mode="RANGE", frame_start=20, frame_end=45,
                      use_custom_sampler=True, guidance=1.5, coordinator_strength=0.0, seed=2)
    assert status == {"FINISHED"}
    meta = edit_metadata(obj.animation_data.action)
    settings = meta["settings"]
    assert list(settings["frames"]) == [20, 45] and settings["guidance"] == 1.5 and settings["coordinator_strength"] == 0.0
    assert stored_settings(obj.animation_data.action).frames == (20, 45)
    original = read_action(obj, source)
    edited = read_action(obj, obj.animation_data.action)
    outside = np.r_[0:19, 45:original.num_frames]           # frames 1..19 and 46..60
    same_rotation = np.abs(np.sum(edited.rotations[outside] * original.rotations[outside], axis=-1))
    assert same_rotation.min() > 1 - 1e-9          # equal up to the quaternion sign
    np.testing.assert_allclose(edited.root_positions[outside], original.root_positions[outside], atol=1e-6)


def test_range_from_scene(empty_scene):
    scene = empty_scene
    scene.frame_start, scene.frame_end = 12, 80
    assert bpy.ops.motionrefit.range_from_scene() == {"FINISHED"}
    s = scene.motionrefit
    assert (s.frame_mode, s.frame_start, s.frame_end) == ("RANGE", 12, 80)
    scene.use_preview_range = True
    scene.frame_preview_start, scene.frame_preview_end = 100, 130
    bpy.ops.motionrefit.range_from_scene()
    assert (s.frame_start, s.frame_end) == (100, 130)


def test_same_seed_same_result(rig_with_action, tiny_weights):
    obj, _ = rig_with_action
    run_edit(tiny_weights, instruction="kick", seed=9)
    first = obj.animation_data.action
    bpy.ops.motionrefit.restore_source()
    run_edit(tiny_weights, instruction="kick", seed=9)
    second = obj.animation_data.action
    assert second.name.startswith("Walk | kick") and second != first
    np.testing.assert_array_equal(read_action(obj, first).rotations, read_action(obj, second).rotations)


@pytest.mark.parametrize("case", ["empty instruction", "frames outside", "reversed range", "too short",
                                  "bad weights", "no action", "not smplx"])
def test_failing_edit_leaves_scene_unchanged(rig_with_action, tiny_weights, tmp_path, case):
    obj, source = rig_with_action
    weights = tiny_weights
    settings = {"instruction": "raise the left arm"}
    expected = None
    if case == "empty instruction":
        settings["instruction"], expected = "   ", "Type an instruction"
    elif case == "frames outside":
        settings.update(frame_mode="RANGE", frame_start=500, frame_end=600)
        expected = "outside the clip"
    elif case == "reversed range":
        settings.update(frame_mode="RANGE", frame_start=40, frame_end=20)
        expected = "is reversed"
    elif case == "too short":
        from motionrefit_addon.blender.action_io import write_action
        from tests.ui.conftest import random_clip
        source = write_action(obj, random_clip(frames=30), "Short")   # 1 s < the model's 1.5 s
        expected = "too short"
    elif case == "bad weights":
        weights, expected = tmp_path / "no-weights-here", "manifest"
    elif case == "no action":
        obj.animation_data.action = None
        expected = "has no action"
    elif case == "not smplx":
        arm = bpy.data.armatures.new("Chain")
        other = bpy.data.objects.new("Chain", arm)
        bpy.context.scene.collection.objects.link(other)
        bpy.context.view_layer.objects.active = other
        expected = "poll.. Not a humanoid rig"  # the Edit button is disabled with the reason (rig_support)
    state = scene_state(obj)
    curves = fcurve_snapshot(source, obj)
    with pytest.raises(RuntimeError, match=expected):
        run_edit(weights, **settings)
    assert scene_state(obj) == state
    after = fcurve_snapshot(source, obj)
    assert all(np.array_equal(curves[k], after[k]) for k in curves)
    rt = bpy.context.window_manager.motionrefit_runtime
    assert (rt.last_message_is_error or case == "not smplx") and not rt.running


def test_failure_while_storing_rolls_back(rig_with_action, tiny_weights):
    """An error after the new action exists (here: a frame number too large for an ID property)
    removes it again and restores the assignment and fake-user flags."""
    from motionrefit_addon.blender.operators import apply_result, prepare_job
    obj, source = rig_with_action
    source.use_fake_user = False
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    job = prepare_job(bpy.context, str(tiny_weights))
    job.run()
    assert job.error is None
    state = scene_state(obj)
    good = job.result
    broken = good.with_(meta={**good.meta, "settings": {**good.meta["settings"], "frames": [1, 2 ** 40]}})
    with pytest.raises((OverflowError, TypeError, ValueError)):
        apply_result(job, broken)
    assert scene_state(obj) == state and not source.use_fake_user
    assert apply_result(job, good).name == "Walk | raise the left arm"


def test_undo_and_back_to_source(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    assert MOTIONREFIT_OT_flags() == {"REGISTER", "UNDO"}
    run_edit(tiny_weights, instruction="raise the left arm")
    edited = obj.animation_data.action
    # Headless Blender keeps no undo stack (ed.undo cannot run), so the explicit restore is tested.
    assert not bpy.ops.ed.undo.poll()
    assert bpy.ops.motionrefit.restore_source() == {"FINISHED"}
    assert obj.animation_data.action == source
    assert edited.name in bpy.data.actions and edited.use_fake_user     # the edit is kept
    with pytest.raises(RuntimeError, match="not a MotionReFit edit"):
        bpy.ops.motionrefit.restore_source()
    # Chained edits go back one step at a time.
    run_edit(tiny_weights, instruction="raise the left arm")
    first = obj.animation_data.action
    run_edit(tiny_weights, instruction="wave")
    assert edit_metadata(obj.animation_data.action)["previous_action"] == first.name
    bpy.ops.motionrefit.restore_source()
    assert obj.animation_data.action == first


def MOTIONREFIT_OT_flags():
    return set(bpy.types.MOTIONREFIT_OT_edit.bl_options)


def test_action_name_is_cut_to_blender_limit():
    name = edited_action_name("A very long source action name", "walk " * 30)
    assert len(name.encode("utf-8")) <= 63 and name.endswith("\u2026")
    assert edited_action_name("Walk", "winke mit der rechten Hand") == "Walk | winke mit der rechten Hand"
    long_unicode = edited_action_name("走る", "走る" * 40)
    assert len(long_unicode.encode("utf-8")) <= 63


def test_worker_thread_cancel(rig_with_action, tiny_weights):
    """The threaded path (used by invoke): cancelling through the event raises the engine's
    Cancelled in the worker and nothing is applied."""
    from motionrefit_addon.blender.operators import prepare_job
    obj, _ = rig_with_action
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    job = prepare_job(bpy.context, str(tiny_weights))
    state = scene_state(obj)
    job.cancel_event.set()
    job.start()
    job.thread.join(30)
    assert type(job.error).__name__ == "Cancelled" and job.result is None
    assert scene_state(obj) == state
    job = prepare_job(bpy.context, str(tiny_weights))
    job.start()
    job.thread.join(60)
    assert job.error is None and job.progress == 1.0 and job.result.num_frames == 60


# -- USD -------------------------------------------------------------------------------------

@pytest.mark.parametrize("naming", ["mpi", "meshcapade"])
def test_usd_export_matches_blender_pose(empty_scene, tmp_path, naming):
    from pxr import Usd, UsdSkel
    from motionrefit_addon.blender.action_io import write_action
    from motionrefit_addon.blender.neutral_rig import create_neutral_rig
    from motionrefit_addon.blender.rig import detect_rig
    from motionrefit_addon.core.skeleton import JOINT_NAMES
    from tests.ui.conftest import random_clip
    from mathutils import Euler, Vector
    scene = empty_scene
    scene.render.fps = 24
    obj = create_neutral_rig(scene, naming=naming)
    obj.location = obj.location + Vector((0.3, -1.2, 0.1))
    obj.rotation_euler = Euler((obj.rotation_euler.x + 0.0, 0.2, 0.7))
    write_action(obj, random_clip(frames=12, seed=4, start=3, fps=24.0), "Jump")
    bpy.context.view_layer.objects.active = obj
    path = tmp_path / "jump.usda"
    assert bpy.ops.motionrefit.export_usd(filepath=str(path), scope="ACTIVE") == {"FINISHED"}
    stage = Usd.Stage.Open(str(path))
    assert stage.GetFramesPerSecond() == 24 and stage.GetTimeCodesPerSecond() == 24
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (3, 14)
    skel = next(UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    query = UsdSkel.Cache().GetSkelQuery(skel)
    detect_rig(obj)
    bones = [_bone_for(obj, j) for j in JOINT_NAMES]
    worst = 0.0
    for frame in range(3, 15):
        scene.frame_set(frame)
        bpy.context.view_layer.update()
        mw = np.array(obj.matrix_world)
        heads = np.array([mw[:3, :3] @ np.array(obj.pose.bones[b].head) + mw[:3, 3] for b in bones])
        skel_xf = np.array([np.array(m) for m in query.ComputeJointSkelTransforms(Usd.TimeCode(frame))])
        world = np.array(skel.ComputeLocalToWorldTransform(Usd.TimeCode(frame)))
        usd = skel_xf[:, 3, :3] @ world[:3, :3] + world[3, :3]
        worst = max(worst, float(np.abs(usd - heads).max()))
    print(f"USD parity ({naming}, Blender {bpy.app.version_string}): max error {worst:.2e} m")
    assert worst < 1e-5


def _bone_for(obj, joint: str) -> str:
    from motionrefit_addon.core.skeleton import NAME_ALIASES
    for name in (joint, *NAME_ALIASES.get(joint, ())):
        if name in obj.pose.bones:
            return name
    raise KeyError(joint)


def test_usd_export_all_edits(rig_with_action, tiny_weights, tmp_path):
    from pxr import Usd, UsdSkel
    obj, _ = rig_with_action
    with pytest.raises(RuntimeError, match="no MotionReFit edits"):
        bpy.ops.motionrefit.export_usd(filepath=str(tmp_path / "none.usda"), scope="EDITED")
    run_edit(tiny_weights, instruction="raise the left arm")
    bpy.ops.motionrefit.restore_source()
    run_edit(tiny_weights, instruction="wave", seed=1)
    path = tmp_path / "edits.usdc"
    assert bpy.ops.motionrefit.export_usd(filepath=str(path), scope="EDITED") == {"FINISHED"}
    stage = Usd.Stage.Open(str(path))
    anims = [p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
    instructions = sorted(p.GetCustomData()["motionrefit"]["instruction"] for p in anims)
    assert instructions == ["raise the left arm", "wave"]
    assert sorted(p.GetCustomData()["motionrefit"]["name"] for p in anims) == [
        "Walk | raise the left arm", "Walk | wave"]


# -- CLI command -----------------------------------------------------------------------------

def test_cli_command_wraps_cli_run(registered_addon, capsys):
    pytest.importorskip("motionrefit_addon.cli")
    from motionrefit_addon.blender.cli_command import motionrefit_command
    assert motionrefit_command(["--help"]) == 0
    assert "edit" in capsys.readouterr().out
    assert motionrefit_command(["no-such-command"]) == 2


# -- the interactive path ---------------------------------------------------------------------

def test_invoke_falls_back_to_execute_in_background(rig_with_action, tiny_weights):
    obj, _ = rig_with_action
    assert bpy.app.background
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    status = bpy.ops.motionrefit.edit("INVOKE_DEFAULT", weights_folder=str(tiny_weights))
    assert status == {"FINISHED"} and obj.animation_data.action.name == "Walk | raise the left arm"


class _ModalDriver:
    """Plays the operator instance and the event loop that headless Blender does not have: the real
    ``modal`` and ``_finish`` code runs against a real worker thread and a real window timer."""

    from motionrefit_addon.blender.operators import MOTIONREFIT_OT_edit as _op
    modal = _op.modal
    _finish = _op._finish

    def __init__(self, job):
        self._job, self.reports = job, []
        self._timer = bpy.context.window_manager.event_timer_add(0.1, window=bpy.context.window)
        rt = bpy.context.window_manager.motionrefit_runtime   # what invoke() sets
        rt.running, rt.cancel_requested, rt.progress = True, False, 0.0

    def report(self, kind, message):
        self.reports.append((set(kind), message))

    def run(self, first_event=None, timeout=60.0):
        import time
        rt = bpy.context.window_manager.motionrefit_runtime
        seen = []
        if first_event is not None:
            seen.append(self.modal(bpy.context, first_event))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self.modal(bpy.context, types.SimpleNamespace(type="TIMER", value="NOTHING"))
            seen.append((status, rt.progress))
            if status & {"FINISHED", "CANCELLED"}:
                return status, seen
            time.sleep(0.02)
        raise AssertionError("the modal edit did not finish")


def test_modal_timer_applies_result(rig_with_action, tiny_weights):
    from motionrefit_addon.blender.operators import prepare_job
    obj, source = rig_with_action
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    job = prepare_job(bpy.context, str(tiny_weights))
    job.start()
    driver = _ModalDriver(job)
    status, seen = driver.run()
    assert status == {"FINISHED"} and driver._timer is None
    assert obj.animation_data.action.name == "Walk | raise the left arm"
    rt = bpy.context.window_manager.motionrefit_runtime
    assert not rt.running and rt.progress == 1.0
    assert driver.reports and driver.reports[-1][0] == {"INFO"}


def test_modal_escape_cancels_without_changes(rig_with_action, tiny_weights):
    from motionrefit_addon.blender.operators import prepare_job
    obj, _ = rig_with_action
    state = scene_state(obj)
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    job = prepare_job(bpy.context, str(tiny_weights))
    job.cancel_event.clear()
    driver = _ModalDriver(job)
    esc = types.SimpleNamespace(type="ESC", value="PRESS")
    assert driver.modal(bpy.context, esc) == {"RUNNING_MODAL"} and job.cancel_event.is_set()
    job.start()
    status, _ = driver.run()
    assert status == {"CANCELLED"} and scene_state(obj) == state
    rt = bpy.context.window_manager.motionrefit_runtime
    assert not rt.running and not rt.last_message_is_error and "cancelled" in rt.last_message
    # The panel's Cancel button takes the same path (it sets cancel_requested).
    job = prepare_job(bpy.context, str(tiny_weights))
    driver = _ModalDriver(job)
    assert bpy.ops.motionrefit.cancel_edit() == {"FINISHED"} and rt.cancel_requested
    mouse = types.SimpleNamespace(type="MOUSEMOVE", value="NOTHING")
    assert driver.modal(bpy.context, mouse) == {"PASS_THROUGH"} and job.cancel_event.is_set()
    job.start()
    status, _ = driver.run()
    assert status == {"CANCELLED"} and scene_state(obj) == state


def test_cancel_after_the_worker_finished_still_wins(rig_with_action, tiny_weights):
    """Issue 16: the worker has a result, the user presses Cancel before the modal timer collected
    it: the edit is dropped (nothing changes, "cancelled"), not applied."""
    from motionrefit_addon.blender.operators import prepare_job
    obj, _ = rig_with_action
    state = scene_state(obj)
    bpy.context.scene.motionrefit.instruction = "raise the left arm"
    job = prepare_job(bpy.context, str(tiny_weights))
    driver = _ModalDriver(job)
    job.start()
    job.thread.join(60)
    assert job.result is not None and job.error is None        # finished, not yet collected
    assert bpy.ops.motionrefit.cancel_edit() == {"FINISHED"}
    status, _ = driver.run()
    rt = bpy.context.window_manager.motionrefit_runtime
    assert status == {"CANCELLED"} and scene_state(obj) == state
    assert "cancelled" in rt.last_message and "Created" not in rt.last_message and not rt.running
    assert driver.reports[-1] == ({"INFO"}, "Edit cancelled: nothing was changed")


def test_edit_with_the_shipped_weights(rig_with_action):
    """No weights folder given: the operator uses the add-on's own weights/. Until a trained denoiser
    ships, that must be a clear error that changes nothing; afterwards, a real edit."""
    import json
    from pathlib import Path
    obj, source = rig_with_action
    manifest = json.loads((Path(__file__).resolve().parents[2] / "motionrefit_addon" / "weights" /
                           "manifest.json").read_text())
    bpy.context.scene.motionrefit.instruction = "raise the left arm higher"
    bpy.context.scene.motionrefit.quality = "DRAFT"
    if "denoiser" not in manifest["files"]:
        state = scene_state(obj)
        with pytest.raises(RuntimeError, match="no trained denoiser"):
            bpy.ops.motionrefit.edit()
        assert scene_state(obj) == state
    else:
        assert bpy.ops.motionrefit.edit() == {"FINISHED"}
        meta = edit_metadata(obj.animation_data.action)
        assert meta["model_version"] == manifest["model_version"] and meta["settings"]["steps"] == 10
