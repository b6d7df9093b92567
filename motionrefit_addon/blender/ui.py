"""The MotionReFit N-panel (View3D sidebar, tab "MotionReFit").

Layout: armature + action, instruction, frame range, seed, quality, optional guidance/coordinator
strength, the Edit button (or, while an edit runs, a progress bar and Cancel), the last result or
error, then "Back to Source Action" for an edited action and "Export USD". The "Variations" sub-panel
(:class:`MOTIONREFIT_PT_variations`, shown while the armature plays a variation) lists the run's actions with
Preview and Keep, and "Remove Unkept".
"""
from __future__ import annotations

import bpy

from .edited_action import edit_metadata, is_kept, variation_actions
from .operators import active_armature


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

        layout.prop(settings, "instruction", text="")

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
        col.prop(settings, "keep_root_path")
        row = col.row(align=True)
        row.prop(settings, "key_tolerance_deg")
        row.prop(settings, "key_tolerance_cm")
        col.prop(settings, "use_custom_sampler")
        sub = col.column(align=True)
        sub.enabled = settings.use_custom_sampler
        sub.prop(settings, "guidance")
        sub.prop(settings, "coordinator_strength")

        if rt.running:
            row = layout.row(align=True)
            row.progress(factor=rt.progress, type="BAR", text=rt.status or "Editing")
            row.operator("motionrefit.cancel_edit", text="", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.4
            row.operator("motionrefit.edit", text="Edit", icon="PLAY")

        if rt.last_message:
            layout.label(text=rt.last_message, icon="ERROR" if rt.last_message_is_error else "CHECKMARK")

        if obj is not None:
            ad = obj.animation_data
            meta = edit_metadata(ad.action) if ad is not None else None
            if meta is not None:
                box = layout.box()
                box.label(text=f"\u201c{meta.get('instruction', '')}\u201d", icon="TEXT")
                seed = (meta.get("settings") or {}).get("seed", "?")
                box.label(text=f"seed {seed}, model {meta.get('model_version', '?')}")
                box.operator("motionrefit.restore_source", icon="LOOP_BACK")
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


CLASSES = (MOTIONREFIT_PT_edit, MOTIONREFIT_PT_variations)
