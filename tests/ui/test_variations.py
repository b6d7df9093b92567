"""Variations in Blender: one panel Edit with Variations N creates N new actions (each with its seed, the
source untouched), the Variations sub-panel lists them, Preview assigns one, Keep marks it, Remove Unkept
deletes the others (the kept one and the source stay). Real bpy, the tiny ONNX weights."""
from __future__ import annotations

import types
from unittest import mock

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender.action_io import read_action  # noqa: E402
from motionrefit_addon.blender.edited_action import (edit_metadata, is_kept, stored_settings,  # noqa: E402
                                                     variation_actions)
from tests.ui.test_blender_ui import called, check_layout_calls, fcurve_snapshot, run_edit, scene_state  # noqa: E402


def draw_variations():
    from motionrefit_addon.blender.ui import MOTIONREFIT_PT_variations
    layout = mock.MagicMock()
    MOTIONREFIT_PT_variations.draw(types.SimpleNamespace(layout=layout), bpy.context)
    return layout


def test_one_edit_creates_n_variations_and_keeps_the_source(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    before = fcurve_snapshot(source, obj)
    assert run_edit(tiny_weights, instruction="raise the left arm", seed=5, quality="DRAFT", variations=3) == {"FINISHED"}
    run = variation_actions(obj.animation_data.action)
    assert [a.name for a in run] == [f"Walk | raise the left arm (v{k})" for k in (1, 2, 3)]
    assert obj.animation_data.action == run[0]                              # the first is previewed
    metas = [edit_metadata(a) for a in run]
    assert [m["settings"]["seed"] for m in metas] == [5, 6, 7]
    assert [m["variation"] for m in metas] == [1, 2, 3] and all(m["variations"] == 3 for m in metas)
    assert len({m["variation_group"] for m in metas}) == 1 and not any(is_kept(a) for a in run)
    assert all(m["source_action"] == "Walk" and m["previous_action"] == "Walk" for m in metas)
    assert all(a.use_fake_user for a in run) and source.use_fake_user
    after = fcurve_snapshot(source, obj)
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    clips = [read_action(obj, a) for a in run]
    assert not np.allclose(clips[0].rotations, clips[1].rotations, atol=1e-4)   # different candidates
    rt = bpy.context.window_manager.motionrefit_runtime
    assert "3 variations" in rt.last_message and not rt.last_message_is_error

    # variation 2 is the single edit with its seed (6)
    bpy.ops.motionrefit.restore_source()
    assert run_edit(tiny_weights, instruction="raise the left arm", seed=6, quality="DRAFT", variations=1) == {"FINISHED"}
    single = obj.animation_data.action
    assert single.name == "Walk | raise the left arm" and "variation_group" not in edit_metadata(single)
    assert stored_settings(single) == stored_settings(run[1])
    np.testing.assert_allclose(read_action(obj, single).rotations, clips[1].rotations, atol=1e-6)


def test_panel_lists_previews_keeps_and_removes_unkept(rig_with_action, tiny_weights):
    from motionrefit_addon.blender.ui import MOTIONREFIT_PT_variations
    obj, source = rig_with_action
    assert not MOTIONREFIT_PT_variations.poll(bpy.context)                 # nothing to list yet
    run_edit(tiny_weights, instruction="wave", seed=0, quality="DRAFT", variations=4)
    run = variation_actions(obj.animation_data.action)
    assert len(run) == 4 and MOTIONREFIT_PT_variations.poll(bpy.context)
    layout = draw_variations()
    ops = [(a[0]) for a, _ in called(layout, "operator")]
    assert ops.count("motionrefit.preview_variation") == 4 and ops.count("motionrefit.keep_variation") == 4
    assert "motionrefit.remove_unkept" in ops
    labels = [kw.get("text", "") for _, kw in called(layout, "label")]
    assert [t for t in labels if t.startswith("v")] == ["v1  seed 0", "v2  seed 1", "v3  seed 2", "v4  seed 3"]
    check_layout_calls(layout)

    with pytest.raises(RuntimeError, match="Keep at least one variation"):
        bpy.ops.motionrefit.remove_unkept()                                 # nothing kept: refused
    assert bpy.ops.motionrefit.preview_variation(action_name=run[2].name) == {"FINISHED"}
    assert obj.animation_data.action == run[2]
    assert bpy.ops.motionrefit.keep_variation(action_name=run[2].name) == {"FINISHED"}
    assert is_kept(run[2]) and not is_kept(run[1])
    assert bpy.ops.motionrefit.keep_variation(action_name=run[1].name) == {"FINISHED"}
    assert bpy.ops.motionrefit.keep_variation(action_name=run[1].name) == {"FINISHED"}   # toggled back off
    assert not is_kept(run[1])
    bpy.ops.motionrefit.preview_variation(action_name=run[0].name)          # an unkept one is playing
    kept_name, unkept = run[2].name, [a.name for a in run if a != run[2]]
    assert MOTIONREFIT_OT_flags("MOTIONREFIT_OT_remove_unkept") == {"REGISTER", "UNDO"}
    assert bpy.ops.motionrefit.remove_unkept() == {"FINISHED"}
    names = {a.name for a in bpy.data.actions}
    assert names == {"Walk", kept_name} and not (set(unkept) & names)
    assert obj.animation_data.action.name == kept_name                       # the kept one took over
    assert variation_actions(obj.animation_data.action) == [bpy.data.actions[kept_name]]
    with pytest.raises(RuntimeError, match="not a MotionReFit variation"):
        bpy.ops.motionrefit.preview_variation(action_name="Walk")


def test_remove_unkept_keeps_the_assignment_when_it_stays(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    run_edit(tiny_weights, instruction="kick", quality="DRAFT", variations=2)
    first, second = variation_actions(obj.animation_data.action)
    bpy.ops.motionrefit.keep_variation(action_name=first.name)
    bpy.ops.motionrefit.keep_variation(action_name=second.name)
    assert bpy.ops.motionrefit.remove_unkept() == {"FINISHED"}              # everything kept: nothing removed
    assert {a.name for a in bpy.data.actions} == {"Walk", first.name, second.name}
    assert obj.animation_data.action == first


def test_variations_that_fail_leave_the_scene_unchanged(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    state = scene_state(obj)
    with pytest.raises(RuntimeError, match="use a smaller seed"):        # seed + 1 would not fit an ID property
        run_edit(tiny_weights, instruction="kick", quality="DRAFT", variations=2, seed=2 ** 31 - 1)
    assert scene_state(obj) == state
    with pytest.raises(RuntimeError, match="outside the clip"):
        run_edit(tiny_weights, instruction="kick", variations=3, seed=0, frame_mode="RANGE", frame_start=500,
                 frame_end=600)
    assert scene_state(obj) == state


def test_a_variation_that_cannot_be_stored_rolls_back_all(rig_with_action, tiny_weights):
    """All or nothing: when the third action cannot be written, the first two are removed again."""
    from motionrefit_addon.blender.operators import apply_results, prepare_job
    obj, source = rig_with_action
    source.use_fake_user = False
    scene = bpy.context.scene
    scene.motionrefit.instruction, scene.motionrefit.variations = "raise the left arm", 3
    job = prepare_job(bpy.context, str(tiny_weights))
    job.run()
    assert job.error is None and len(job.results) == 3
    state = scene_state(obj)
    bad = job.results[2]
    broken = bad.with_(meta={**bad.meta, "settings": {**bad.meta["settings"], "frames": [1, 2 ** 40]}})
    with pytest.raises((OverflowError, TypeError, ValueError)):
        apply_results(job, job.results[:2] + [broken])
    assert scene_state(obj) == state and not source.use_fake_user
    assert [a.name for a in apply_results(job, job.results)][-1] == "Walk | raise the left arm (v3)"


def test_cancel_during_variations_changes_nothing(rig_with_action, tiny_weights):
    from motionrefit_addon.blender.operators import prepare_job
    obj, _ = rig_with_action
    scene = bpy.context.scene
    scene.motionrefit.instruction, scene.motionrefit.variations = "raise the left arm", 3
    job = prepare_job(bpy.context, str(tiny_weights))
    assert job.variations == 3
    state = scene_state(obj)
    seen = []
    original = job._on_progress

    def cancel_half_way(fraction, stage=""):
        original(fraction, stage)
        seen.append(fraction)
        if fraction > 0.4:
            job.cancel_event.set()
    job._on_progress = cancel_half_way
    job.start()
    job.thread.join(60)
    assert type(job.error).__name__ == "Cancelled" and job.results == []
    assert 0.4 < max(seen) < 0.9 and scene_state(obj) == state


def MOTIONREFIT_OT_flags(name):
    return set(getattr(bpy.types, name).bl_options)


def test_variation_classes_register_and_unregister(registered_addon):
    names = ("MOTIONREFIT_OT_preview_variation", "MOTIONREFIT_OT_keep_variation", "MOTIONREFIT_OT_remove_unkept",
             "MOTIONREFIT_PT_variations")
    assert all(hasattr(bpy.types, n) for n in names)
    assert "variations" in bpy.context.scene.motionrefit.bl_rna.properties
    registered_addon.unregister()
    try:
        assert not any(hasattr(bpy.types, n) for n in names)
    finally:
        registered_addon.register()
