"""The one writer of an edited action: a new action keyed from an edit's result, with its provenance.

Used by the panel's operator (``operators.apply_result``) and by the command line (``cli.write_output``):

* the new action is named ``"<source> | <instruction>"`` (whitespace collapsed, cut to Blender's 63-byte
  ID limit, :func:`edited_action_name`), assigned to the armature, and kept with a fake user; so is the
  source action, which is never modified;
* its ``"motionrefit"`` custom property group (:data:`EDIT_PROPERTY`) holds the provenance: instruction,
  source / previous action (``source_kind``: ``"action"`` when ``source_action`` names the action that was
  edited, ``"file"`` for a clip read from a file; :func:`source_action_of` finds it again), object, model
  version, the frames written, and the edit's
  :class:`~motionrefit_addon.core.settings.EditSettings` whole as the ``settings`` sub-group (settings
  that are ``None`` -- the whole action, ``root_guidance`` as ``guidance``, no noise limit -- are left
  out: ID properties cannot hold ``None``; :func:`stored_settings` reads them back), and what the edit's
  Affect resolved to: ``affect_parts`` (the free parts, comma-separated) and ``affect_source`` (``choice``,
  ``part_head`` or ``word_rule``; :func:`affect_summary` is the panel's line);
* the keys (:mod:`.edit_keys`): only the bone channels the edit changed get keys, Bézier keys reduced to the
  settings' ``key_tolerance_deg``/``key_tolerance_cm`` inside the edited frames, the source's own keys
  outside; every other F-curve is the source's, copied; what was written is the ``keys`` sub-group;
* on an armature that is not SMPL-X (:func:`.rig_support.rig_support`: Mixamo, Rigify, BVH imports, a rig
  completed in the Rig Mapping panel) the edit goes back onto the rig's own bones
  (:func:`.rig_retarget.write_rig_action`; Rigify: its FK controls);
* all or nothing: if anything fails half way the previous assignment, the action list and the fake-user
  flags are restored before the error propagates.

Variations (:func:`write_edited_actions`, one run of ``Editor.edit_variations``): one new action per candidate,
named ``"<source> | <instruction> (vK)"``, each with its own settings (its seed) and ``variation`` (K),
``variations`` (N), ``variation_group`` (one id per run, shared by its actions) and ``kept`` (False) in the
group; the first is assigned. :func:`variation_actions` lists a run's actions, :func:`remove_unkept` deletes
the ones not kept (never the source, never a kept one).
"""
from __future__ import annotations

import uuid

import bpy

from ..core.clip import Clip
from ..core.settings import EditSettings
from . import compat
from .action_io import write_action
from ..core.rigmap import RigMatch
from .edit_keys import KeyReduction
from .rig_support import rig_support

#: Name of the custom property group stored on every action MotionReFit creates.
EDIT_PROPERTY = "motionrefit"
#: Blender ID names hold at most 63 bytes (UTF-8) on 4.2 .. 5.0.
MAX_ID_NAME_BYTES = 63
#: Largest whole number an ID property holds (32-bit): the largest seed an edited action can record.
MAX_ID_INT = 2 ** 31 - 1


def edited_action_name(source_name: str, instruction: str, suffix: str = "") -> str:
    """``"<source> | <instruction><suffix>"`` with whitespace collapsed, cut to Blender's 63-byte ID limit
    (the ``suffix``, e.g. a variation's ``" (v2)"``, is always kept whole)."""
    name = f"{source_name} | {' '.join(instruction.split())}"
    budget = MAX_ID_NAME_BYTES - len(suffix.encode("utf-8"))
    if len(name.encode("utf-8")) <= budget:
        return name + suffix
    budget -= len("\u2026".encode("utf-8"))
    cut = name.encode("utf-8")[:budget].decode("utf-8", errors="ignore").rstrip()
    return cut + "\u2026" + suffix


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


def source_action_of(action):
    """``(source, why)``: the action the edit ``action`` was made from (``None`` and a reason when it is not
    an edit, came from a file, or its source was deleted or renamed). Edits stored before ``source_kind``
    existed name their source action the same way."""
    meta = edit_metadata(action)
    if meta is None:
        return None, f"'{action.name if action is not None else ''}' is not a MotionReFit edit"
    name = str(meta.get("source_action") or "")
    if meta.get("source_kind", "action") != "action" or not name:
        return None, f"'{action.name}' was made from a file, not from an action in this scene"
    source = bpy.data.actions.get(name)
    if source is None:
        return None, f"the source action '{name}' of '{action.name}' no longer exists (deleted or renamed)"
    return source, ""


def affect_summary(meta: dict | None) -> str:
    """One short line for the panel: an edited action's Affect and, for Auto, what it resolved to (e.g.
    ``"Affect: Auto → right arm"``, ``"Affect: Legs"``); ``""`` for an edit stored without it. How Auto
    decided (part head or word rule) is the action's ``affect_source``."""
    from ..core.affect import CHOICES, choice_id, describe_parts

    if not meta or "affect_parts" not in meta:
        return ""
    choice = choice_id((meta.get("settings") or {}).get("affect", "")) or "auto"
    if choice != "auto":
        return f"Affect: {CHOICES[choice][0]}"
    parts = [p for p in str(meta["affect_parts"]).split(",") if p]
    try:
        what = describe_parts(parts)
    except ValueError:
        what = str(meta["affect_parts"])
    return f"Affect: Auto → {what}"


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


def write_edited_action(obj, source_action, result: Clip, *, extra: dict | None = None, rig_map=None):
    """Key ``result`` (a :meth:`core.engine.Editor.edit` result: its ``meta`` holds ``instruction``,
    ``model_version`` and ``settings``) as a new action on ``obj`` and return it; see the module docstring.

    ``source_action``: the action that was edited (``None``: a clip from a file, named after ``obj``);
    ``extra``: more plain-typed provenance entries (the panel adds ``quality`` and ``seconds``);
    ``rig_map``: for a rig that is not SMPL-X, the :class:`~..core.rigmap.RigMatch` it was read with, or a
    map for :func:`.rig_support.rig_support` (default: detection plus the armature's stored mapping)."""
    return write_edited_actions(obj, source_action, [result], extra=extra, rig_map=rig_map)[0]


def write_edited_actions(obj, source_action, results, *, extra: dict | None = None, rig_map=None) -> list:
    """Key every result of one run (``Editor.edit_variations``; one result: exactly :func:`write_edited_action`)
    as a new action on ``obj``; returns them in order, the first assigned. All or nothing: if any fails,
    none is left. With more than one result the actions are a variations run (see the module docstring).
    ``rig_map``: as for :func:`write_edited_action`."""
    results = list(results)
    if not results:
        raise ValueError("write_edited_actions needs at least one result")
    source_name = source_action.name if source_action is not None else obj.name
    state = _snapshot(obj)
    previous = state["action"]
    many = len(results) > 1
    group = uuid.uuid4().hex[:12] if many else None
    actions = []
    try:
        if isinstance(rig_map, RigMatch):
            match = rig_map
        else:
            match = rig_support(obj, rig_map).require(f"Armature '{obj.name}'").match
        for k, result in enumerate(results, 1):
            instruction = str(result.meta.get("instruction", ""))
            name = edited_action_name(source_name, instruction, f" (v{k})" if many else "")
            settings = result.meta.get("settings")
            stored = EditSettings.from_dict(settings) if isinstance(settings, dict) else EditSettings()
            keys = KeyReduction(tolerance_deg=stored.key_tolerance_deg, tolerance_cm=stored.key_tolerance_cm)
            if match is None:  # SMPL-X
                action = write_action(obj, result, name, keys=keys, edit_range=stored.frames,
                                      source_action=source_action)
            else:  # any other humanoid: back onto the rig's own bones (the source read again gives the offsets)
                from .rig_retarget import read_rig_action, write_rig_action
                frames = (result.start_frame, result.start_frame + result.num_frames - 1)
                _, rig_state = read_rig_action(obj, source_action, frames, match=match)
                action = write_rig_action(obj, rig_state, result, name, source_action=source_action, keys=keys,
                                          edit_range=stored.frames)
            meta = {"instruction": instruction, "source_action": source_name,
                    "source_kind": "action" if source_action is not None else "file", "object": obj.name,
                    "previous_action": previous.name if previous is not None else "",
                    "model_version": str(result.meta.get("model_version", "")),
                    "frame_start": int(result.start_frame), "frame_count": int(result.num_frames),
                    "fps": float(result.fps)}
            report = action.pop("motionrefit_keys", None)
            if report is not None:
                meta["keys"] = report.to_dict() if hasattr(report, "to_dict") else dict(report)
            if isinstance(settings, dict):
                meta["settings"] = {k: v for k, v in settings.items() if v is not None}
            if isinstance(result.meta.get("affect_parts"), str):   # what Affect resolved to (Auto's choice)
                meta["affect_parts"] = result.meta["affect_parts"]
                meta["affect_source"] = str((result.meta.get("affect") or {}).get("source", ""))
            if many:
                meta.update(variation=k, variations=len(results), variation_group=group, kept=False)
            for key, value in (extra or {}).items():
                if isinstance(value, (str, bool, int, float)):
                    meta[key] = value
            action[EDIT_PROPERTY] = meta
            action.use_fake_user = True
            actions.append(action)
            if source_action is not None:
                source_action.use_fake_user = True
            if many and source_action is not None and match is not None:
                compat.assign_action(obj, source_action)   # the rig writer reads the source from the armature
        if many:
            compat.assign_action(obj, actions[0])
    except BaseException:
        _restore(obj, state)
        raise
    return actions


def variation_actions(action) -> list:
    """Every action of the variations run ``action`` belongs to (its ``variation_group``), by variation
    number; ``[]`` when ``action`` is not a variation."""
    meta = edit_metadata(action)
    group = meta.get("variation_group") if meta else None
    if not group:
        return []
    found = [a for a in bpy.data.actions if (m := edit_metadata(a)) is not None and m.get("variation_group") == group]
    return sorted(found, key=lambda a: (int(edit_metadata(a).get("variation", 0)), a.name))


def is_kept(action) -> bool:
    """Whether the variation ``action`` was marked kept."""
    meta = edit_metadata(action)
    return bool(meta and meta.get("kept"))


def set_kept(action, kept: bool) -> None:
    """Mark the variation ``action`` kept (or not)."""
    action[EDIT_PROPERTY]["kept"] = bool(kept)


def remove_unkept(obj, action) -> tuple[list[str], object]:
    """Delete the variations of ``action``'s run that are not kept; the kept ones and the source stay.

    ``obj`` keeps its assignment if it still exists, else gets the first kept variation (or, with none kept,
    the run's previous action). Returns ``(removed action names, the action now assigned)``."""
    run = variation_actions(action)
    if not run:
        raise ValueError(f"'{action.name if action is not None else None}' is not a MotionReFit variation")
    kept = [a for a in run if is_kept(a)]
    doomed = [a for a in run if not is_kept(a)]
    assigned = compat.assigned_action(obj)
    if assigned is None or assigned in doomed:
        fallback = kept[0] if kept else bpy.data.actions.get(edit_metadata(run[0]).get("previous_action") or "")
        if fallback is not None:
            compat.assign_action(obj, fallback)
    names = [a.name for a in doomed]
    for a in doomed:
        bpy.data.actions.remove(a)
    return names, compat.assigned_action(obj)
