"""The one writer of an edited action: a new action keyed from an edit's result, with its provenance.

Used by the panel's operator (``operators.apply_result``) and by the command line (``cli.write_output``):

* the new action is named ``"<source> | <instruction>"`` (whitespace collapsed, cut to Blender's 63-byte
  ID limit, :func:`edited_action_name`), assigned to the armature, and kept with a fake user; so is the
  source action, which is never modified;
* its ``"motionrefit"`` custom property group (:data:`EDIT_PROPERTY`) holds the provenance: instruction,
  source / previous action, object, model version, the frames written, and the edit's
  :class:`~motionrefit_addon.core.settings.EditSettings` whole as the ``settings`` sub-group (settings
  that are ``None`` -- the whole action, ``root_guidance`` as ``guidance``, no noise limit -- are left
  out: ID properties cannot hold ``None``; :func:`stored_settings` reads them back);
* all or nothing: if anything fails half way the previous assignment, the action list and the fake-user
  flags are restored before the error propagates.
"""
from __future__ import annotations

import bpy

from ..core.clip import Clip
from ..core.settings import EditSettings
from .action_io import write_action
from .rig import is_smplx_armature

#: Name of the custom property group stored on every action MotionReFit creates.
EDIT_PROPERTY = "motionrefit"
#: Blender ID names hold at most 63 bytes (UTF-8) on 4.2 .. 5.0.
MAX_ID_NAME_BYTES = 63


def edited_action_name(source_name: str, instruction: str) -> str:
    """``"<source> | <instruction>"`` with whitespace collapsed, cut to Blender's 63-byte ID limit."""
    name = f"{source_name} | {' '.join(instruction.split())}"
    if len(name.encode("utf-8")) <= MAX_ID_NAME_BYTES:
        return name
    budget = MAX_ID_NAME_BYTES - len("\u2026".encode("utf-8"))
    cut = name.encode("utf-8")[:budget].decode("utf-8", errors="ignore").rstrip()
    return cut + "\u2026"


def edit_metadata(action) -> dict | None:
    """The ``"motionrefit"`` group stored on an edited action, as a plain dict (``None`` if absent)."""
    group = action.get(EDIT_PROPERTY) if action is not None else None
    if group is None:
        return None
    return group.to_dict() if hasattr(group, "to_dict") else dict(group)


def stored_settings(action) -> EditSettings | None:
    """The :class:`EditSettings` an edited action was made with (``None`` if it is not an edit)."""
    meta = edit_metadata(action)
    if meta is None or not isinstance(meta.get("settings"), dict):
        return None
    return EditSettings.from_dict(meta["settings"])


def _snapshot(obj) -> dict:
    ad = obj.animation_data
    state = {"actions": {a.as_pointer() for a in bpy.data.actions},
             "had_animation_data": ad is not None,
             "action": ad.action if ad is not None else None,
             "fake_users": {a.as_pointer(): a.use_fake_user for a in bpy.data.actions}}
    if ad is not None and hasattr(ad, "action_slot"):
        state["slot_handle"] = ad.action_slot_handle if ad.action is not None else None
    return state


def _restore(obj, state: dict) -> None:
    """Undo whatever :func:`write_edited_action` did to ``obj`` and ``bpy.data.actions``."""
    ad = obj.animation_data
    if ad is not None:
        ad.action = state["action"]
        handle = state.get("slot_handle")
        if handle is not None and state["action"] is not None:
            for slot in state["action"].slots:
                if slot.handle == handle:
                    ad.action_slot = slot
                    break
    for action in list(bpy.data.actions):
        if action.as_pointer() not in state["actions"]:
            bpy.data.actions.remove(action)
    for action in bpy.data.actions:
        flag = state["fake_users"].get(action.as_pointer())
        if flag is not None and action.use_fake_user != flag:
            action.use_fake_user = flag
    if not state["had_animation_data"] and obj.animation_data is not None:
        obj.animation_data_clear()


def write_edited_action(obj, source_action, result: Clip, *, extra: dict | None = None):
    """Key ``result`` (a :meth:`core.engine.Editor.edit` result: its ``meta`` holds ``instruction``,
    ``model_version`` and ``settings``) as a new action on ``obj`` and return it; see the module docstring.

    ``source_action``: the action that was edited (``None``: a clip from a file, named after ``obj``);
    ``extra``: more plain-typed provenance entries (the panel adds ``quality`` and ``seconds``)."""
    instruction = str(result.meta.get("instruction", ""))
    source_name = source_action.name if source_action is not None else obj.name
    state = _snapshot(obj)
    previous = state["action"]
    try:
        name = edited_action_name(source_name, instruction)
        if is_smplx_armature(obj):
            action = write_action(obj, result, name)
        else:  # any other humanoid: back onto the rig's own bones (the source read again gives the mapping)
            from .rig_retarget import read_rig_action, write_rig_action
            frames = (result.start_frame, result.start_frame + result.num_frames - 1)
            _, rig_state = read_rig_action(obj, source_action, frames)
            action = write_rig_action(obj, rig_state, result, name, source_action=source_action)
        meta = {"instruction": instruction, "source_action": source_name, "object": obj.name,
                "previous_action": previous.name if previous is not None else "",
                "model_version": str(result.meta.get("model_version", "")),
                "frame_start": int(result.start_frame), "frame_count": int(result.num_frames),
                "fps": float(result.fps)}
        settings = result.meta.get("settings")
        if isinstance(settings, dict):
            meta["settings"] = {k: v for k, v in settings.items() if v is not None}
        for key, value in (extra or {}).items():
            if isinstance(value, (str, bool, int, float)):
                meta[key] = value
        action[EDIT_PROPERTY] = meta
        action.use_fake_user = True
        if source_action is not None:
            source_action.use_fake_user = True
    except BaseException:
        _restore(obj, state)
        raise
    return action
