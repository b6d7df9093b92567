"""MotionReFit operators: edit the active armature's action (or, for an edit, its source action again),
cancel a running edit, go back to the source action, preview / keep / remove variations, fill in an example
or recent instruction, take the model's guidance values, show the last result in full, export actions as
UsdSkel (with the mesh on request).

Threading (``motionrefit.edit``): ``invoke`` reads every bpy input on the main thread (the action as a
:class:`~motionrefit_addon.core.clip.Clip`), runs ``core.engine.edit`` in a worker thread that touches
only numpy/onnxruntime, and polls it from a modal timer (progress into
``WindowManager.motionrefit_runtime``; ESC or the Cancel button sets the cancel event). Each tick redraws
every area that shows the armature or its animation (:data:`REDRAW_AREA_TYPES`, in every window) and the
status bar, which shows a progress bar of its own while the edit runs. The result is
applied on the main thread: a **new** action assigned to the armature, named
``"<source> | <instruction>"``, carrying the settings in its ``"motionrefit"`` custom property group
(written by :func:`.edited_action.write_edited_action`, the same writer the command line uses).
The source action is never modified and keeps a fake user. In background mode (``bpy.app.background``)
``invoke`` runs ``execute`` synchronously. A cancelled or failed edit changes nothing; if applying the
result fails half way, everything it did is rolled back (:func:`apply_result`).

The panel's values become one :class:`~motionrefit_addon.core.settings.EditSettings` in :func:`prepare_job`
(on the main thread, on the weights manifest's defaults), which the worker passes unchanged to the engine.
"Edit from Source" (``motionrefit.edit`` with ``from_source``) edits the action the active edit was made
from, with the panel's current settings, instead of editing the edit again (chaining).

Result messages: ``last_message`` holds the whole text (also reported to the Info log); ``last_label`` a short
form that fits the sidebar at its default width (:func:`short_label`); the panel draws the label as a
button whose tooltip, and click, give the whole text (``motionrefit.show_result``).

Variations (the panel's Variations count N > 1): one Edit samples N candidates in one batched run
(``core.engine.edit_variations``, seeds Seed .. Seed + N - 1) and creates N new actions
(:func:`.edited_action.write_edited_actions`, all or nothing), the first assigned. ``motionrefit.preview_variation``
assigns one, ``motionrefit.keep_variation`` marks it kept, ``motionrefit.remove_unkept`` deletes the run's
others (never the source action).

Undo: the operators are ``{'REGISTER', 'UNDO'}``, so Blender's undo restores the previous assignment.
``motionrefit.restore_source`` does the same explicitly (it reassigns the action that was active before
the edit, recorded on the edited action), which also works where Blender has no undo stack (headless).
"""
from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..core.clip import Clip
from ..core.settings import EditSettings
from . import compat
from .edited_action import (EDIT_PROPERTY, MAX_ID_INT, edit_metadata, edited_action_name, is_kept,  # noqa: F401
                            remove_unkept, set_kept, source_action_of, variation_actions, write_edited_action,
                            write_edited_actions)
from .props import addon_preferences, edit_overrides
from .status import show_progress

USD_EXTENSIONS = (".usd", ".usda", ".usdc")


class UserError(Exception):
    """A problem the user can fix (no armature selected, empty instruction, ...)."""


# --------------------------------------------------------------------------------------------
# Helpers (main thread unless stated)
# --------------------------------------------------------------------------------------------

def active_armature(context):
    """The active armature, or the armature parenting the active object (e.g. the SMPL-X mesh)."""
    obj = getattr(context, "active_object", None)
    if obj is not None and obj.type != "ARMATURE":
        obj = obj.parent
    if obj is None or obj.type != "ARMATURE":
        return None
    return obj


def _active_action(obj):
    ad = obj.animation_data
    return ad.action if ad is not None else None


def known_error_types() -> tuple[type, ...]:
    """Errors whose message is written for the user (reported as is, no traceback)."""
    from ..core.errors import Cancelled, EditError
    from ..io.usd import UsdUnavailableError
    from ..core.weights import WeightsError
    from .rig import RigError
    return (UserError, EditError, WeightsError, RigError, UsdUnavailableError, Cancelled)


def is_known_error(exc: BaseException) -> bool:
    return isinstance(exc, known_error_types())


def describe_error(exc: BaseException) -> str:
    """A one-line message for the user: the error's own message for known errors, the type otherwise."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if is_known_error(exc):
        return text
    return f"Unexpected {type(exc).__name__}: {text} (see the system console for details)"


def _is_cancellation(exc: BaseException) -> bool:
    from ..core.errors import Cancelled
    return isinstance(exc, Cancelled)


def _weights_folder(context) -> str | None:
    prefs = addon_preferences(context)
    folder = bpy.path.abspath(prefs.weights_folder) if prefs is not None and prefs.weights_folder else ""
    return folder or None


_DEFAULTS_CACHE: dict = {}


def model_defaults(context, weights_folder: str | None = None) -> tuple[EditSettings | None, str]:
    """``(settings, "")``: the :class:`EditSettings` an edit with no overrides would run with -- the loaded
    model's ``sampler_defaults`` (``weights_folder``, else the preference, else the bundled model) -- or
    ``(None, why)`` when its manifest cannot be read. Cached per manifest file and modification time, so
    the panel can ask on every redraw."""
    from ..core.weights import DEFAULT_FOLDER, MANIFEST_NAME, load_manifest
    folder = weights_folder or _weights_folder(context)
    path = Path(folder) / MANIFEST_NAME if folder else Path(DEFAULT_FOLDER) / MANIFEST_NAME
    try:
        key = (str(path), path.stat().st_mtime_ns)
    except OSError:
        return None, f"no model at {path.parent} (manifest.json is missing)"
    if key not in _DEFAULTS_CACHE:
        try:
            defaults = load_manifest(path.parent, verify=False).sampler_defaults
            _DEFAULTS_CACHE.clear()
            _DEFAULTS_CACHE[key] = (EditSettings.from_defaults(defaults), "")
        except Exception as exc:  # shown on the panel, never raised from draw()
            return None, describe_error(exc)
    return _DEFAULTS_CACHE[key]


#: Text width of a label in the sidebar at its default width and UI scale, next to an icon: what showed of a
#: longer result label ("Created 'demo_w...arm higher'", 160 px at the UI's 11 pt).
LABEL_PX = 160
#: The same in characters, where text cannot be measured (~5.7 px a character of English text).
LABEL_CHARS = 28
#: Blender's UI text size (``UI_DEFAULT_TEXT_POINTS``).
UI_TEXT_POINTS = 11


def text_width(text: str) -> float | None:
    """Width in pixels of ``text`` in Blender's UI font at UI scale 1 (``None`` where it cannot be measured).
    Safe during drawing: the UI sets its font size again before each text it draws."""
    try:
        import blf
        blf.size(0, UI_TEXT_POINTS)
        return float(blf.dimensions(0, text)[0])
    except Exception:
        return None


def short_label(text: str, width_px: float = LABEL_PX) -> str:
    """``text`` cut at a word boundary (inside a word if it must) so that it, with an ellipsis when cut, is at
    most ``width_px`` wide (:func:`text_width`; where that is unknown, :data:`LABEL_CHARS` characters)."""
    text = " ".join(str(text).split())
    if text_width(text) is None:
        fits = lambda t: len(t) <= LABEL_CHARS  # noqa: E731
    else:
        fits = lambda t: text_width(t) <= width_px  # noqa: E731
    if fits(text):
        return text
    words = text.split(" ")
    while len(words) > 1 and not fits(" ".join(words).rstrip(" ,.:;") + "\u2026"):
        words.pop()
    cut = " ".join(words).rstrip(" ,.:;")
    while cut and not fits(cut + "\u2026"):
        cut = cut[:-1]
    return cut + "\u2026"


def set_result(context, message: str, *, error: bool, label: str | None = None) -> None:
    """Store an edit's result for the panel: the whole ``message`` and its short ``label``."""
    rt = context.window_manager.motionrefit_runtime
    rt.last_message, rt.last_message_is_error = message, error
    rt.last_label = short_label(label if label is not None else message)


# --------------------------------------------------------------------------------------------
# The edit job: inputs read on the main thread, engine run anywhere, result applied on the main thread
# --------------------------------------------------------------------------------------------

@dataclass
class EditJob:
    """One edit request. ``run`` may execute in a worker thread: it touches no bpy data."""

    object_name: str
    action_name: str
    clip: Clip
    instruction: str
    settings: EditSettings
    quality: str = "STANDARD"
    variations: int = 1
    weights_folder: str | None = None
    rig_match: object = None      # the RigMatch a non-SMPL-X rig was read with (None: SMPL-X)
    progress: float = 0.0
    status: str = "Starting"
    cancel_event: threading.Event = field(default_factory=threading.Event)
    result: Clip | None = None                     # the first (with one variation: the only) result
    results: list = field(default_factory=list)    # every variation's result, in order
    error: BaseException | None = None
    seconds: float = 0.0
    thread: threading.Thread | None = None

    def _on_progress(self, fraction, stage: str = "", *_args) -> None:
        """``core.engine`` progress callback ``(fraction 0..1, stage name)``; runs in the worker."""
        self.progress = min(max(float(fraction), 0.0), 1.0)
        self.status = f"{str(stage).capitalize() or 'Editing'} {self.progress * 100:.0f} %"

    def run(self) -> None:
        """Run the engine; stores ``result`` or ``error`` (never raises)."""
        start = time.perf_counter()
        try:
            from ..core import engine
            if self.variations == 1:
                self.results = [engine.edit(self.clip, self.instruction, self.settings, weights=self.weights_folder,
                                            progress=self._on_progress, cancel=self.cancel_event)]
            else:
                self.results = engine.edit_variations(self.clip, self.instruction, self.settings, self.variations,
                                                      weights=self.weights_folder, progress=self._on_progress,
                                                      cancel=self.cancel_event)
            self.result = self.results[0]
            self.progress, self.status = 1.0, "Done"
        except BaseException as exc:  # reported on the main thread
            self.error = exc
            if not is_known_error(exc):
                traceback.print_exc()
        finally:
            self.seconds = time.perf_counter() - start

    def start(self) -> None:
        self.thread = threading.Thread(target=self.run, name="motionrefit-edit", daemon=True)
        _RUNNING_JOBS.add(self)
        self.thread.start()

    def __hash__(self) -> int:
        return id(self)


_RUNNING_JOBS: set[EditJob] = set()


def cancel_running_jobs(timeout: float = 10.0) -> None:
    """Ask every running edit to stop and wait for the worker threads (used by ``unregister``)."""
    for job in list(_RUNNING_JOBS):
        job.cancel_event.set()
    for job in list(_RUNNING_JOBS):
        if job.thread is not None:
            job.thread.join(timeout)
        _RUNNING_JOBS.discard(job)


def prepare_job(context, weights_folder: str | None = None, *, from_source: bool = False) -> EditJob:
    """Read everything the edit needs from bpy (main thread). Raises :class:`UserError` or the
    Blender layer's errors with a message that says what to do.

    ``from_source``: the active action must be a MotionReFit edit; the edit runs on the action it was made
    from (:func:`~.edited_action.source_action_of`), with the panel's current settings."""
    obj = active_armature(context)
    if obj is None:
        raise UserError("Select an armature first (an SMPL-X or another humanoid rig; the active object is not "
                        "an armature)")
    from .rig_support import rig_support
    support = rig_support(obj)
    support.require(f"Armature '{obj.name}'")  # the reason the Edit button shows, and what matched
    action = _active_action(obj)
    if action is None:
        raise UserError(f"'{obj.name}' has no action to edit: assign or import an animation first")
    if from_source:
        source, why = source_action_of(action)
        if source is None:
            raise UserError(f"Edit from Source: {why}; use Edit to edit the active action itself")
        action = source
    panel = context.scene.motionrefit
    instruction = " ".join(panel.instruction.split())
    if not instruction:
        raise UserError("Type an instruction first, e.g. \"raise the left arm higher\"")
    weights_folder = weights_folder or _weights_folder(context)
    from ..core.weights import load_manifest
    defaults = load_manifest(weights_folder, verify=False).sampler_defaults  # verified when the edit loads it
    settings = EditSettings.from_defaults(defaults, **edit_overrides(panel))
    from ..core.settings import check_variations
    variations = check_variations(int(panel.variations))
    last_seed = settings.variation(variations - 1).seed
    if last_seed > MAX_ID_INT:
        raise UserError(f"Seed {settings.seed} with {variations} variations needs seeds up to {last_seed}, but an "
                        f"action can record seeds up to {MAX_ID_INT}: use a smaller seed")
    if support.match is None:
        from .action_io import read_action
        clip = read_action(obj, action)
    else:  # any other humanoid: retargeted in, written back onto its own bones by apply_result
        from .rig_retarget import read_rig_action
        clip = read_rig_action(obj, action, match=support.match)[0]
    return EditJob(object_name=obj.name, action_name=action.name, clip=clip, instruction=instruction,
                   settings=settings, quality=panel.quality, variations=variations, weights_folder=weights_folder,
                   rig_match=support.match)


def apply_result(job: EditJob, result: Clip):
    """Write ``result`` as a new action on the job's armature (main thread) and return it.

    All or nothing: on any error the previous assignment, the action list and the fake-user flags are
    restored before the error propagates."""
    return apply_results(job, [result])[0]


def apply_results(job: EditJob, results: list) -> list:
    """Write every result of the job (its variations) as new actions on its armature (main thread); all or
    nothing, like :func:`apply_result`. Returns the actions, the first assigned."""
    obj = bpy.data.objects.get(job.object_name)
    if obj is None:
        raise UserError(f"the armature '{job.object_name}' was removed or renamed during the edit; "
                        "nothing was changed")
    source = bpy.data.actions.get(job.action_name)
    if source is None:
        raise UserError(f"the action '{job.action_name}' was removed or renamed during the edit; "
                        "nothing was changed")
    return write_edited_actions(obj, source, results, rig_map=job.rig_match,
                                extra={"quality": job.quality, "seconds": round(float(job.seconds), 3)})


# --------------------------------------------------------------------------------------------
# Operators
# --------------------------------------------------------------------------------------------

def _runtime(context):
    return context.window_manager.motionrefit_runtime


#: Editors that show the armature or its animation, redrawn on every progress tick: 3D views, the dope
#: sheet (the timeline is a dope sheet mode since 2.8x), graph editor, NLA and the properties editor.
REDRAW_AREA_TYPES = frozenset({"VIEW_3D", "DOPESHEET_EDITOR", "GRAPH_EDITOR", "NLA_EDITOR", "PROPERTIES"})


def areas_to_redraw(context) -> list:
    """Every area of :data:`REDRAW_AREA_TYPES` in every window of ``context.window_manager``."""
    wm = getattr(context, "window_manager", None)
    return [area for window in (wm.windows if wm is not None else ())
            for area in (window.screen.areas if window.screen is not None else ())
            if area.type in REDRAW_AREA_TYPES]


def _redraw(context, *, running: bool = True) -> None:
    for area in areas_to_redraw(context):
        area.tag_redraw()
    show_progress(context, running)


class MOTIONREFIT_OT_edit(bpy.types.Operator):
    """Edit the active armature's action from the text instruction (creates a new action; SMPL-X or any
    humanoid rig the rig maps or the Rig Mapping panel cover)"""

    bl_idname = "motionrefit.edit"
    bl_label = "Edit Motion"
    bl_options = {"REGISTER", "UNDO"}

    weights_folder: StringProperty(
        name="Model Folder", default="", subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"},
        description="Weights folder to use instead of the add-on preference / the bundled model (scripts)")
    from_source: BoolProperty(
        name="From Source", default=False, options={"HIDDEN", "SKIP_SAVE"},
        description="Edit the action the active edit was made from (with the current settings) instead of "
                    "editing the edit again")

    @classmethod
    def description(cls, _context, properties):
        if properties.from_source:
            return ("Edit again from the action this edit was made from, with the current instruction and "
                    "settings (a new action; this edit is kept)")
        return cls.__doc__

    _job: EditJob | None = None
    _timer = None

    @classmethod
    def poll(cls, context):
        if _runtime(context).running:
            cls.poll_message_set("An edit is already running")
            return False
        obj = active_armature(context)
        if obj is None:
            cls.poll_message_set("Select an armature (an SMPL-X or another humanoid rig)")
            return False
        from .rig_support import rig_support
        support = rig_support(obj)
        if not support.supported:
            cls.poll_message_set(support.reason)
            return False
        return True

    # -- shared ------------------------------------------------------------------------------
    def _prepare(self, context) -> EditJob | None:
        rt = _runtime(context)
        try:
            return prepare_job(context, bpy.path.abspath(self.weights_folder) if self.weights_folder else None,
                               from_source=self.from_source)
        except Exception as exc:
            message = describe_error(exc)
            set_result(context, message, error=True)
            self.report({"ERROR"}, message)
            return None

    def _finish(self, context, job: EditJob) -> set[str]:
        rt = _runtime(context)
        # A Cancel that came after the worker finished but before this collected the result still
        # wins: the user pressed it, so the finished edit is dropped, not applied.
        cancelled = job.cancel_event.is_set() or rt.cancel_requested
        rt.running, rt.cancel_requested = False, False
        _RUNNING_JOBS.discard(job)
        if job.error is not None or cancelled:
            if cancelled or _is_cancellation(job.error):
                set_result(context, "Edit cancelled: nothing was changed", error=False,
                           label="Cancelled: nothing changed")
                self.report({"INFO"}, rt.last_message)
                return {"CANCELLED"}
            message = describe_error(job.error)
            set_result(context, message, error=True)
            self.report({"ERROR"}, message)
            return {"CANCELLED"}
        try:
            actions = apply_results(job, job.results)
        except Exception as exc:
            if not is_known_error(exc):
                traceback.print_exc()
            message = f"Could not store the edit: {describe_error(exc)}"
            set_result(context, message, error=True)
            self.report({"ERROR"}, message)
            return {"CANCELLED"}
        rt.progress = 1.0
        if len(actions) == 1:
            set_result(context, f"Created '{actions[0].name}' from '{job.action_name}' in {job.seconds:.1f} s",
                       error=False, label=f"Edit created ({job.seconds:.1f} s)")
        else:
            set_result(context, f"Created {len(actions)} variations in {job.seconds:.1f} s: previewing "
                                f"'{actions[0].name}'; keep the ones you want, then Remove Unkept",
                       error=False, label=f"{len(actions)} variations ({job.seconds:.1f} s)")
        self.report({"INFO"}, rt.last_message)
        from .examples import remember_instruction
        remember_instruction(job.instruction)
        return {"FINISHED"}

    # -- synchronous (scripts, background mode, tests) ---------------------------------------
    def execute(self, context):
        job = self._prepare(context)
        if job is None:
            return {"CANCELLED"}
        rt = _runtime(context)
        rt.running, rt.progress, rt.status, rt.cancel_requested = True, 0.0, "Editing", False
        job.run()
        return self._finish(context, job)

    # -- interactive: worker thread + modal timer --------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        job = self._prepare(context)
        if job is None:
            return {"CANCELLED"}
        rt = _runtime(context)
        rt.running, rt.progress, rt.status, rt.cancel_requested = True, 0.0, "Starting", False
        set_result(context, "", error=False)
        self._job = job
        job.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        _redraw(context)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job, rt = self._job, _runtime(context)
        if (event.type == "ESC" and event.value == "PRESS") or rt.cancel_requested:
            if not job.cancel_event.is_set():
                job.cancel_event.set()
                rt.status = "Cancelling"
            if event.type == "ESC":
                return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        rt.progress = job.progress
        if not job.cancel_event.is_set():
            rt.status = job.status
        _redraw(context)
        if job.thread is not None and job.thread.is_alive():
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        result = self._finish(context, job)
        _redraw(context, running=False)
        return result

    def cancel(self, context):
        # Called when Blender aborts the modal operator (e.g. the file is closed).
        if self._job is not None:
            self._job.cancel_event.set()
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        rt = _runtime(context)
        rt.running, rt.cancel_requested = False, False
        show_progress(context, False)


class MOTIONREFIT_OT_cancel_edit(bpy.types.Operator):
    """Stop the running MotionReFit edit (nothing is changed)"""

    bl_idname = "motionrefit.cancel_edit"
    bl_label = "Cancel Edit"
    bl_options = {"INTERNAL"}

    @classmethod
    def poll(cls, context):
        return _runtime(context).running

    def execute(self, context):
        _runtime(context).cancel_requested = True
        for job in list(_RUNNING_JOBS):
            job.cancel_event.set()
        return {"FINISHED"}


class MOTIONREFIT_OT_restore_source(bpy.types.Operator):
    """Assign again the action that was active before this MotionReFit edit (the edit is kept)"""

    bl_idname = "motionrefit.restore_source"
    bl_label = "Back to Source Action"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = active_armature(context)
        if obj is None or edit_metadata(_active_action(obj)) is None:
            cls.poll_message_set("The active action is not a MotionReFit edit")
            return False
        return True

    def execute(self, context):
        obj = active_armature(context)
        meta = edit_metadata(_active_action(obj))
        name = meta.get("previous_action") or meta.get("source_action")
        target = bpy.data.actions.get(name) if name else None
        if target is None:
            self.report({"ERROR"}, f"The source action '{name}' no longer exists")
            return {"CANCELLED"}
        compat.assign_action(obj, target)
        self.report({"INFO"}, f"Assigned '{target.name}' again")
        return {"FINISHED"}


def _variation(context, name: str):
    """The armature and the variation action ``name`` of its run (raises :class:`UserError`)."""
    obj = active_armature(context)
    if obj is None:
        raise UserError("Select the armature the variations were made on")
    action = bpy.data.actions.get(name) if name else _active_action(obj)
    meta = edit_metadata(action)
    if action is None or not meta or not meta.get("variation_group"):
        raise UserError(f"'{name or (action.name if action else '')}' is not a MotionReFit variation")
    return obj, action


class MOTIONREFIT_OT_preview_variation(bpy.types.Operator):
    """Assign this variation to the armature to play it (the other variations and the source are kept)"""

    bl_idname = "motionrefit.preview_variation"
    bl_label = "Preview Variation"
    bl_options = {"REGISTER", "UNDO"}

    action_name: StringProperty(name="Action", default="", options={"SKIP_SAVE"},
                                description="The variation to assign to the armature")

    def execute(self, context):
        try:
            obj, action = _variation(context, self.action_name)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        compat.assign_action(obj, action)
        return {"FINISHED"}


class MOTIONREFIT_OT_keep_variation(bpy.types.Operator):
    """Mark this variation kept (or not): Remove Unkept deletes the variations that are not kept"""

    bl_idname = "motionrefit.keep_variation"
    bl_label = "Keep Variation"
    bl_options = {"REGISTER", "UNDO"}

    action_name: StringProperty(name="Action", default="", options={"SKIP_SAVE"},
                                description="The variation to keep or no longer keep")
    keep: EnumProperty(name="Keep", default="TOGGLE", description="Keep the variation, no longer keep it, or toggle",
                       items=[("TOGGLE", "Toggle", "Keep it if not kept, else no longer"),
                              ("KEEP", "Keep", "Keep it"), ("UNKEEP", "Don't Keep", "No longer keep it")],
                       options={"SKIP_SAVE"})

    def execute(self, context):
        try:
            _, action = _variation(context, self.action_name)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        set_kept(action, not is_kept(action) if self.keep == "TOGGLE" else self.keep == "KEEP")
        return {"FINISHED"}


class MOTIONREFIT_OT_remove_unkept(bpy.types.Operator):
    """Delete the variations of this run that are not kept (the kept ones and the source action stay)"""

    bl_idname = "motionrefit.remove_unkept"
    bl_label = "Remove Unkept"
    bl_options = {"REGISTER", "UNDO"}

    action_name: StringProperty(name="Action", default="", options={"SKIP_SAVE"},
                                description="A variation of the run (default: the armature's action)")

    @classmethod
    def poll(cls, context):
        obj = active_armature(context)
        run = variation_actions(_active_action(obj)) if obj is not None else []
        if not run:
            cls.poll_message_set("The active action is not a MotionReFit variation")
            return False
        if not any(is_kept(a) for a in run):
            cls.poll_message_set("Keep at least one variation first")
            return False
        return True

    def execute(self, context):
        try:
            obj, action = _variation(context, self.action_name)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if not any(is_kept(a) for a in variation_actions(action)):
            self.report({"ERROR"}, "Keep at least one variation first (nothing was removed)")
            return {"CANCELLED"}
        removed, assigned = remove_unkept(obj, action)
        self.report({"INFO"}, f"Removed {len(removed)} variation(s); '{assigned.name}' is assigned")
        return {"FINISHED"}


class MOTIONREFIT_OT_range_from_scene(bpy.types.Operator):
    """Set the edit range to the scene's preview range (if on) or its frame range"""

    bl_idname = "motionrefit.range_from_scene"
    bl_label = "Range from Scene"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        scene = context.scene
        preview = scene.use_preview_range
        first = scene.frame_preview_start if preview else scene.frame_start
        last = scene.frame_preview_end if preview else scene.frame_end
        settings = scene.motionrefit
        settings.frame_mode = "RANGE"
        settings.frame_start, settings.frame_end = first, max(first, last)
        return {"FINISHED"}


class MOTIONREFIT_OT_set_instruction(bpy.types.Operator):
    """Use this instruction"""

    bl_idname = "motionrefit.set_instruction"
    bl_label = "Set Instruction"
    bl_options = {"REGISTER", "UNDO", "INTERNAL"}

    text: StringProperty(name="Instruction", default="", options={"SKIP_SAVE"},
                         description="The instruction to put into the panel's instruction field")

    @classmethod
    def description(cls, _context, properties):
        return f"Use \u201c{properties.text}\u201d as the instruction"

    def execute(self, context):
        context.scene.motionrefit.instruction = " ".join(self.text.split())
        return {"FINISHED"}


class MOTIONREFIT_OT_guidance_from_model(bpy.types.Operator):
    """Set Guidance and Coordinator to the loaded model's defaults (what an edit uses with Custom Guidance off)"""

    bl_idname = "motionrefit.guidance_from_model"
    bl_label = "Model Defaults"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        defaults, why = model_defaults(context)
        if defaults is None:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        panel = context.scene.motionrefit
        panel.guidance, panel.coordinator_strength = defaults.guidance, defaults.coordinator_strength
        return {"FINISHED"}


class MOTIONREFIT_OT_show_result(bpy.types.Operator):
    """Show the whole message of the last edit"""

    bl_idname = "motionrefit.show_result"
    bl_label = "Last Result"
    bl_options = {"INTERNAL"}

    @classmethod
    def description(cls, context, _properties):
        return _runtime(context).last_message or cls.__doc__

    def execute(self, context):
        rt = _runtime(context)
        if not rt.last_message:
            return {"CANCELLED"}
        self.report({"WARNING" if rt.last_message_is_error else "INFO"}, rt.last_message)
        if not bpy.app.background and context.window is not None:
            import textwrap
            lines = textwrap.wrap(rt.last_message, 70)

            def draw(menu, _context):
                for line in lines:
                    menu.layout.label(text=line)
            context.window_manager.popup_menu(draw, title="MotionReFit",
                                              icon="ERROR" if rt.last_message_is_error else "INFO")
        return {"FINISHED"}


def ensure_pxr() -> None:
    """Make ``pxr`` importable: Blender's own bundled USD when it is not on ``sys.path`` already
    (the PyPI bpy module keeps it in a separate folder). Raises ``UsdUnavailableError`` otherwise."""
    import importlib.util
    import os
    import sys
    if importlib.util.find_spec("pxr") is None:
        bundled = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib",
                               f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages")
        if os.path.isdir(os.path.join(bundled, "pxr")) and bundled not in sys.path:
            sys.path.append(bundled)
    from ..io.usd import import_pxr
    import_pxr()


def actions_to_export(obj, scope: str) -> list:
    """The actions ``motionrefit.export_usd`` writes for ``obj``: its active action (``'ACTIVE'``) or
    every MotionReFit edit made on it (``'EDITED'``), sorted by name."""
    if scope == "ACTIVE":
        action = _active_action(obj)
        return [action] if action is not None else []
    edited = [a for a in bpy.data.actions
              if (meta := edit_metadata(a)) is not None and meta.get("object") == obj.name]
    return sorted(edited, key=lambda a: a.name)


class MOTIONREFIT_OT_export_usd(bpy.types.Operator, ExportHelper):
    """Export the armature's active action, or all its MotionReFit edits, as UsdSkel animation, optionally with
    the armature's meshes through Blender's own USD exporter"""

    bl_idname = "motionrefit.export_usd"
    bl_label = "Export USD"
    bl_options = {"REGISTER"}

    filename_ext = ".usda"
    filter_glob: StringProperty(default="*.usd;*.usda;*.usdc", options={"HIDDEN"},
                                description="Files the file browser lists")
    scope: EnumProperty(
        name="Actions", default="ACTIVE", description="Which of the armature's actions go into the file",
        items=[("ACTIVE", "Active Action", "The armature's current action"),
               ("EDITED", "All MotionReFit Edits", "Every action MotionReFit created on this armature")])
    up_axis: EnumProperty(
        name="Up Axis", default="Z",
        items=[("Z", "Z Up", "Blender's convention"), ("Y", "Y Up", "SMPL-X / most other tools")],
        description="Which axis points up in the file")
    include_mesh: BoolProperty(
        name="Include Mesh", default=False,
        description="Also write the armature's meshes (skinned, with materials) through Blender's own USD "
                    "exporter, animated by the active action, under /MotionReFit/Mesh")

    @classmethod
    def poll(cls, context):
        if active_armature(context) is None:
            cls.poll_message_set("Select an SMPL-X armature")
            return False
        return True

    def check(self, _context):
        path = Path(self.filepath)
        if path.suffix.lower() in USD_EXTENSIONS or not self.filepath:
            return False
        self.filepath = bpy.path.ensure_ext(self.filepath, self.filename_ext)
        return True

    def execute(self, context):
        obj = active_armature(context)
        if not self.filepath:
            self.report({"ERROR"}, "Choose a file name ending in .usd, .usda or .usdc")
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath))
        if path.suffix.lower() not in USD_EXTENSIONS:
            path = path.with_name(path.name + self.filename_ext)
        actions = actions_to_export(obj, self.scope)
        if not actions:
            what = "an action" if self.scope == "ACTIVE" else "MotionReFit edits"
            self.report({"ERROR"}, f"'{obj.name}' has no {what} to export")
            return {"CANCELLED"}
        try:
            ensure_pxr()
            from ..io.usd import write_usd_skel
            from .action_io import read_action
            clips = []
            for action in actions:
                clip = read_action(obj, action)
                meta = {**clip.meta, **(edit_metadata(action) or {}), "name": action.name}
                meta = {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}
                clips.append(clip.with_(meta=meta))
            if self.include_mesh:
                from .usd_mesh import MeshExport, rig_meshes
                meshes = rig_meshes(obj, context.view_layer)
                active = _active_action(obj)
                if not meshes:
                    raise UserError(f"'{obj.name}' has no mesh parented to it or deformed by it; "
                                    "untick Include Mesh to export the animation only")
                if active is None:
                    raise UserError(f"Include Mesh needs an action on '{obj.name}' (the mesh moves with it)")
                first, last = (int(round(f)) for f in active.frame_range)
                with MeshExport(context, obj, meshes, path, (first, last), self.up_axis) as mesh:
                    write_usd_skel(clips, path, up_axis=self.up_axis, before_save=mesh.add_to)
            else:
                write_usd_skel(clips, path, up_axis=self.up_axis)
        except Exception as exc:
            if not is_known_error(exc):
                traceback.print_exc()
            self.report({"ERROR"}, f"USD export failed: {describe_error(exc)}")
            return {"CANCELLED"}
        mesh = " with the mesh" if self.include_mesh else ""
        self.report({"INFO"}, f"Wrote {len(clips)} action(s){mesh} to {path}")
        return {"FINISHED"}


def menu_export(menu, _context) -> None:
    """File > Export > MotionReFit USD (``TOPBAR_MT_file_export``)."""
    menu.layout.operator(MOTIONREFIT_OT_export_usd.bl_idname, text="MotionReFit USD (.usd, .usda, .usdc)")


CLASSES = (MOTIONREFIT_OT_edit, MOTIONREFIT_OT_cancel_edit, MOTIONREFIT_OT_restore_source,
           MOTIONREFIT_OT_range_from_scene, MOTIONREFIT_OT_export_usd, MOTIONREFIT_OT_preview_variation,
           MOTIONREFIT_OT_keep_variation, MOTIONREFIT_OT_remove_unkept, MOTIONREFIT_OT_set_instruction,
           MOTIONREFIT_OT_guidance_from_model, MOTIONREFIT_OT_show_result)
