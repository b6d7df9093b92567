"""The status bar while an edit runs: a progress bar of the edit in front of the status bar's own content.

``show_progress(context, True)`` installs :func:`draw_status_progress` with ``WorkSpace.status_text_set``
(Blender's way for an add-on to draw into the status bar; it also tags the status bar for redraw, so the
edit operator calls it on every progress tick), ``show_progress(context, False)`` puts Blender's own
status bar back; :func:`remove` does that when the add-on is unregistered.
"""
from __future__ import annotations


def draw_status_progress(header, context) -> None:
    """A progress bar of the running edit, then the status bar's usual content."""
    rt = getattr(context.window_manager, "motionrefit_runtime", None)
    if rt is not None and rt.running:
        row = header.layout.row()
        row.ui_units_x = 12
        row.progress(factor=rt.progress, type="BAR", text=f"MotionReFit: {rt.status or 'Editing'}")
    from bl_ui.space_statusbar import STATUSBAR_HT_header
    original = getattr(STATUSBAR_HT_header, "_draw_orig", None)
    if original is not None and original is not draw_status_progress:
        original(header, context)


def show_progress(context, running: bool) -> None:
    """Show (``running``) or remove the edit's progress in the status bar; either redraws it."""
    workspace = getattr(context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(draw_status_progress if running else None)


def remove() -> None:
    """Put Blender's own status bar back wherever this module's drawing is still installed (``unregister``:
    an add-on disabled mid-edit must not leave its draw function behind)."""
    from bl_ui.space_statusbar import STATUSBAR_HT_header
    if STATUSBAR_HT_header.draw is draw_status_progress:
        STATUSBAR_HT_header.draw = STATUSBAR_HT_header._draw_orig
