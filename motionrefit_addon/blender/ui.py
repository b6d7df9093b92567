"""The MotionReFit N-panel (View3D sidebar, tab "MotionReFit"), its instruction menu and the status bar.

Panel, top to bottom: armature + action; the instruction (a placeholder when empty) with a menu of example
instructions by kind and the recent ones (:class:`MOTIONREFIT_MT_instructions`); frame range; seed, quality,
Affect, keep root path, foot clean-up; guidance: with Custom Guidance off the loaded model's values, greyed -- what
the edit will use (:func:`draw_sampler`) --, with it on the editable fields; the Edit button (or, while an
edit runs, a progress bar and Cancel); the last result as a short label whose tooltip and click give the
whole message; for an edited action its instruction, what its Affect resolved to, "Back to Source Action" and "Edit from Source"; Export
USD. While an edit runs the status bar shows its progress too (:mod:`.status`). The "Variations" sub-panel
(:class:`MOTIONREFIT_PT_variations`, shown while the armature plays a variation) lists the run's actions with
Preview and Keep, and "Remove Unkept".
"""
from __future__ import annotations

import bpy

from . import compat
from .edited_action import affect_summary, edit_metadata, is_kept, variation_actions
from .examples import example_groups, recent_instructions
from .operators import active_armature, model_defaults, short_label

#: The instruction field's hint while it is empty.
INSTRUCTION_PLACEHOLDER = "e.g. raise the left arm higher"


def value_text(value: float) -> str:
    """A guidance value as the panel shows it (two decimals, like the number fields)."""
    return f"{float(value):.2f}"


def _value_row(layout, label: str, value: float) -> None:
    split = layout.split(factor=0.6)
    split.label(text=label)
    split.label(text=value_text(value))


def draw_sampler(layout, context, settings) -> None:
    """Custom Guidance and the guidance values: the model's (greyed) when it is off, the fields when on.
    Root guidance has no field: it is always the model's and shown greyed."""
    layout.prop(settings, "use_custom_sampler")
    defaults, why = model_defaults(context)
    col = layout.column(align=True)
    if settings.use_custom_sampler:
        row = col.row(align=True)
        row.prop(settings, "guidance")
        row.operator("motionrefit.guidance_from_model", text="", icon="LOOP_BACK")
        col.prop(settings, "coordinator_strength")
    sub = col.column(align=True)
    sub.enabled = False
    if defaults is None:
        sub.label(text=short_label(f"Model defaults unknown: {why}"), icon="ERROR")
        return
    if not settings.use_custom_sampler:
        _value_row(sub, "Guidance", defaults.guidance)
        _value_row(sub, "Coordinator", defaults.coordinator_strength)
    _value_row(sub, "Root Guidance", defaults.effective_root_guidance)


class MOTIONREFIT_PT_edit(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MotionReFit"
    bl_label = "MotionReFit"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.motionrefit
        rt = context.window_manager.motionrefit_runtime
        obj = active_armature(context)

        if obj is None:
            layout.label(text="Select an SMPL-X armature", icon="INFO")
        else:
            ad = obj.animation_data
            action = ad.action if ad is not None else None
            col = layout.column(align=True)
            col.label(text=obj.name, icon="ARMATURE_DATA")
            col.label(text=action.name if action is not None else "No action", icon="ACTION")

        row = layout.row(align=True)
        compat.prop_with_placeholder(row, settings, "instruction", INSTRUCTION_PLACEHOLDER, text="")
        row.menu("MOTIONREFIT_MT_instructions", text="", icon="COLLAPSEMENU")

        box = layout.box()
        box.row().prop(settings, "frame_mode", expand=True)
        if settings.frame_mode == "RANGE":
            row = box.row(align=True)
            row.prop(settings, "frame_start")
            row.prop(settings, "frame_end")
            row.operator("motionrefit.range_from_scene", text="", icon="PREVIEW_RANGE")

        col = layout.column()
        col.prop(settings, "seed")
        col.prop(settings, "variations")
        col.prop(settings, "quality")
        col.prop(settings, "affect")
        col.prop(settings, "keep_root_path")
        col.prop(settings, "clean_feet")
        row = col.row(align=True)
        row.prop(settings, "key_tolerance_deg")
        row.prop(settings, "key_tolerance_cm")
        draw_sampler(col, context, settings)

        if rt.running:
            row = layout.row(align=True)
            row.progress(factor=rt.progress, type="BAR", text=rt.status or "Editing")
            row.operator("motionrefit.cancel_edit", text="", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.4
            row.operator("motionrefit.edit", text="Edit", icon="PLAY")

        if rt.last_message:
            layout.operator("motionrefit.show_result", text=rt.last_label or short_label(rt.last_message),
                            icon="ERROR" if rt.last_message_is_error else "CHECKMARK", emboss=False)

        if obj is not None:
            ad = obj.animation_data
            meta = edit_metadata(ad.action) if ad is not None else None
            if meta is not None:
                box = layout.box()
                box.label(text=short_label(f"\u201c{meta.get('instruction', '')}\u201d"), icon="TEXT")
                seed = (meta.get("settings") or {}).get("seed", "?")
                box.label(text=f"seed {seed}, model {meta.get('model_version', '?')}")
                affect = affect_summary(meta)
                if affect:
                    box.label(text=short_label(affect), icon="BONE_DATA")
                col = box.column(align=True)
                col.operator("motionrefit.restore_source", icon="LOOP_BACK")
                op = col.operator("motionrefit.edit", text="Edit from Source", icon="FILE_REFRESH")
                op.from_source = True
        row = layout.row(align=True)
        op = row.operator("motionrefit.export_usd", text="Export USD", icon="EXPORT")
        op.scope = "ACTIVE"
        op = row.operator("motionrefit.export_usd", text="All Edits", icon="EXPORT")
        op.scope = "EDITED"


def _active_variations(context) -> tuple:
    """``(armature, its action, the variations of that action's run)``; the list is empty when there are none."""
    obj = active_armature(context)
    ad = obj.animation_data if obj is not None else None
    action = ad.action if ad is not None else None
    return obj, action, (variation_actions(action) if action is not None else [])


class MOTIONREFIT_PT_variations(bpy.types.Panel):
    """The variations of the run the armature's action belongs to: Preview, Keep, Remove Unkept."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MotionReFit"
    bl_label = "Variations"
    bl_parent_id = "MOTIONREFIT_PT_edit"

    @classmethod
    def poll(cls, context):
        return bool(_active_variations(context)[2])

    def draw(self, context):
        layout = self.layout
        _, active, run = _active_variations(context)
        col = layout.column(align=True)
        for action in run:
            meta = edit_metadata(action) or {}
            seed = (meta.get("settings") or {}).get("seed", "?")
            kept = is_kept(action)
            row = col.row(align=True)
            row.label(text=f"v{meta.get('variation', '?')}  seed {seed}",
                      icon="PLAY" if action == active else "BLANK1")
            op = row.operator("motionrefit.preview_variation", text="Preview", icon="HIDE_OFF",
                              depress=action == active)
            op.action_name = action.name
            op = row.operator("motionrefit.keep_variation", text="Keep", depress=kept,
                              icon="CHECKBOX_HLT" if kept else "CHECKBOX_DEHLT")
            op.action_name = action.name
        kept = sum(is_kept(a) for a in run)
        row = layout.row()
        row.operator("motionrefit.remove_unkept", text=f"Remove Unkept ({len(run) - kept})", icon="TRASH")



# -- the instruction menu ------------------------------------------------------------------------

def _instruction_item(layout, text: str) -> None:
    layout.operator("motionrefit.set_instruction", text=text).text = text


class _ExamplesMenu:
    """One group of :func:`~.examples.example_groups` (``kind``)."""

    kind = ""

    def draw(self, _context):
        for kind, _label, examples in example_groups():
            if kind == self.kind:
                for text in examples:
                    _instruction_item(self.layout, text)


class MOTIONREFIT_MT_examples_body_part(_ExamplesMenu, bpy.types.Menu):
    bl_idname = "MOTIONREFIT_MT_examples_body_part"
    bl_label = "Body Part"
    bl_description = "Replace what a body part does (the model was trained on these motions)"
    kind = "body_part"


class MOTIONREFIT_MT_examples_style(_ExamplesMenu, bpy.types.Menu):
    bl_idname = "MOTIONREFIT_MT_examples_style"
    bl_label = "Style"
    bl_description = "Change how the whole motion is done (the styles the model was trained on)"
    kind = "style"


class MOTIONREFIT_MT_examples_adjust(_ExamplesMenu, bpy.types.Menu):
    bl_idname = "MOTIONREFIT_MT_examples_adjust"
    bl_label = "Adjustment"
    bl_description = "Fine adjustments of posture, reach and timing (the model was trained on these)"
    kind = "adjust"


EXAMPLE_MENUS = (MOTIONREFIT_MT_examples_body_part, MOTIONREFIT_MT_examples_style, MOTIONREFIT_MT_examples_adjust)


class MOTIONREFIT_MT_instructions(bpy.types.Menu):
    bl_idname = "MOTIONREFIT_MT_instructions"
    bl_label = "Instructions"
    bl_description = "Example instructions by kind, and your recent ones"

    def draw(self, _context):
        layout = self.layout
        for menu in EXAMPLE_MENUS:
            layout.menu(menu.bl_idname)
        layout.separator()
        recent = recent_instructions()
        layout.label(text="Recent" if recent else "No recent instructions yet", icon="TIME")
        for text in recent:
            _instruction_item(layout, text)


CLASSES = (MOTIONREFIT_PT_edit, MOTIONREFIT_PT_variations, *EXAMPLE_MENUS, MOTIONREFIT_MT_instructions)
