"""``register()`` / ``unregister()`` for the whole add-on (called from the package's ``__init__``)."""
from __future__ import annotations

import bpy

from . import cli_command, operators, props, rig_mapping_ui, status, ui

# rig_mapping_ui after ui: its sub-panel's parent (MOTIONREFIT_PT_edit) must be registered first
CLASSES = (*props.CLASSES, *operators.CLASSES, *ui.CLASSES, *rig_mapping_ui.CLASSES)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    props.register_properties()
    bpy.types.TOPBAR_MT_file_export.append(operators.menu_export)
    rig_mapping_ui.register_properties()
    cli_command.register()


def unregister() -> None:
    operators.cancel_running_jobs()
    status.remove()
    cli_command.unregister()
    bpy.types.TOPBAR_MT_file_export.remove(operators.menu_export)
    rig_mapping_ui.unregister_properties()
    props.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
