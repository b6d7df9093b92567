"""What the instruction menu offers: example instructions by kind, and the user's recent instructions.

* **Examples** come from ``motionrefit_addon/instruction_examples.json``, generated from the model's training
  phrasing bank by ``python -m models.data examples`` (train phrasings only; the add-on never imports
  ``models``). :func:`example_groups` reads it once.
* **Recent instructions** (the last :data:`MAX_RECENT` that produced an edit, newest first, no repeats) live in
  ``recent_instructions.json`` in the add-on's user folder -- the extension's own folder
  (``bpy.utils.extension_path_user``) when installed as an extension, else ``<Blender config>/motionrefit/``.
  They follow the user from file to file and are never saved into a .blend that is handed on; a missing or
  unreadable file reads as no recent instructions, and a write that fails leaves the previous list.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import bpy

from ..core.atomic import temp_path

EXAMPLES_FILE = Path(__file__).resolve().parents[1] / "instruction_examples.json"
RECENT_FILE_NAME = "recent_instructions.json"
#: How many recent instructions the menu keeps.
MAX_RECENT = 8


@lru_cache(maxsize=1)
def example_groups() -> tuple[tuple[str, str, tuple[str, ...]], ...]:
    """``((kind, label, examples), ...)``: body part, style, adjustment (see the module docstring)."""
    data = json.loads(EXAMPLES_FILE.read_text(encoding="utf-8"))
    return tuple((g["kind"], g["label"], tuple(g["examples"])) for g in data["groups"])


def user_folder() -> Path:
    """The add-on's own user folder (created when missing)."""
    from .props import ADDON_PACKAGE
    if ADDON_PACKAGE.startswith("bl_ext."):
        return Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="", create=True))
    return Path(bpy.utils.user_resource("CONFIG", path="motionrefit", create=True))


def recent_file() -> Path:
    return user_folder() / RECENT_FILE_NAME


def _clean(text: str) -> str:
    return " ".join(str(text).split())


def recent_instructions() -> list[str]:
    """The recent instructions, newest first (``[]`` when none were stored or the file is unreadable)."""
    try:
        data = json.loads(recent_file().read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    items = data.get("recent") if isinstance(data, dict) else None
    if not isinstance(items, list):
        return []
    return [t for t in dict.fromkeys(_clean(i) for i in items if isinstance(i, str)) if t][:MAX_RECENT]


def remember_instruction(text: str) -> list[str]:
    """Put ``text`` first in the recent list (a repeat moves up; at most :data:`MAX_RECENT`) and return the list.
    Never raises: a file that cannot be written keeps the previous list (the edit itself already worked)."""
    text = _clean(text)
    if not text:
        return recent_instructions()
    items = [text] + [t for t in recent_instructions() if t != text]
    items = items[:MAX_RECENT]
    try:
        path = recent_file()
        tmp = temp_path(path.with_suffix(".json"))
        try:
            tmp.write_text(json.dumps({"recent": items}, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
    except OSError as exc:
        print(f"MotionReFit: could not store the recent instructions ({exc})")
    return items
