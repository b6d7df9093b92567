"""``blender --command motionrefit ...``: Blender's command-line door to :func:`motionrefit_addon.cli.run`.

``register()`` installs it with ``bpy.utils.register_cli_command`` (Blender 4.2+); the command exists
when the extension is enabled at start-up (saved preferences or ``--addons bl_ext.user_default.motionrefit``).
"""
from __future__ import annotations

import bpy

COMMAND_ID = "motionrefit"
_handles: list = []


def motionrefit_command(argv) -> int:
    """Run the MotionReFit CLI with the arguments after ``--command motionrefit``; returns the exit code."""
    from .. import cli
    try:
        return int(cli.run(list(argv)) or 0)
    except SystemExit as exc:  # argparse --help / usage errors
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)


def register() -> None:
    if not hasattr(bpy.utils, "register_cli_command") or _handles:
        return
    _handles.append(bpy.utils.register_cli_command(COMMAND_ID, motionrefit_command))


def unregister() -> None:
    while _handles:
        bpy.utils.unregister_cli_command(_handles.pop())
