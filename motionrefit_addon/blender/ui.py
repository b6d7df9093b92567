"""The MotionReFit N-panel (View3D sidebar, tab "MotionReFit").

Layout: armature + action, instruction, frame range, seed, quality, optional guidance/coordinator
strength, the Edit button (or, while an edit runs, a progress bar and Cancel), the last result or
error, then "Back to Source Action" for an edited action and "Export USD".
"""
from __future__ import annotations

import bpy

from .edited_action import edit_metadata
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
        col.prop(settings, "quality")
        col.prop(settings, "keep_root_path")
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


CLASSES = (MOTIONREFIT_PT_edit,)
