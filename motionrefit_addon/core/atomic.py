"""Atomic output files: write ``.NAME.tmpPID.EXT`` next to the output, then ``os.replace`` it.

A process killed mid-save (SIGKILL, a power cut) leaves its temporary file behind -- for a
.blend that is as large as the output. :func:`temp_path` therefore first removes the temporary
files that *dead* processes left in the same folder (:func:`remove_stale_temps`): the PID in the
name says whose file it is, and a file whose process still runs (another save in progress) is
never touched. Files of this pattern only: ``.NAME.tmpPID.EXT`` with EXT one of the output types,
Blender's own ``...EXT@`` (file being written) and ``...EXT1`` (backup) variants of it, and USD's own
temporary file of a ``.usd*`` one, ``.NAME.tmpPID.XXXXXX`` (six letters or digits: the layer is written
there and renamed).
bpy-free, numpy-free.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path

__all__ = ["temp_path", "remove_stale_temps", "process_alive"]

OUTPUT_EXTENSIONS = ("blend", "usd", "usda", "usdc", "bvh", "npz")
_TEMP_NAME = re.compile(r"^\..+\.tmp(?P<pid>\d+)\.(?:(?:%s)(?:@|1)?|[A-Za-z0-9]{6})$" % "|".join(OUTPUT_EXTENSIONS))


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (unsure counts as alive)."""
    if pid <= 0:
        return True
    if pid == os.getpid():
        return True
    if sys.platform == "win32":  # os.kill would terminate the process there
        import ctypes

        kernel32 = ctypes.windll.kernel32
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return kernel32.GetLastError() != 87  # ERROR_INVALID_PARAMETER: no such process
        try:
            code = ctypes.c_ulong()
            ok = kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
            return not ok or code.value == 259  # STILL_ACTIVE
        finally:
            kernel32.CloseHandle(handle)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary output files that dead processes left in ``folder``; returns them.
    Never raises (a folder that cannot be listed, a file that cannot be removed are skipped)."""
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP_NAME.match(entry.name)
        if m is None or process_alive(int(m.group("pid"))):
            continue
        try:
            if entry.is_file(follow_symlinks=False):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary sibling ``.NAME.tmpPID.EXT`` to write ``path`` through, after removing the
    stale ones of dead processes in the same folder."""
    path = Path(path)
    remove_stale_temps(path.parent if str(path.parent) else ".")
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
