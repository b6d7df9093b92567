"""Blender properties of the MotionReFit panel.

* :class:`MOTIONREFIT_PG_settings` on ``Scene.motionrefit``: what the user asks for (saved with the
  .blend): instruction, frame range, seed, variations, quality preset, guidance, coordinator strength, foot
  clean-up, keep root path, Affect.
* :class:`MOTIONREFIT_PG_runtime` on ``WindowManager.motionrefit_runtime``: the state of a running
  edit (never saved): running flag, progress ``0..1``, status text, cancel request, last message.
* :class:`MOTIONREFIT_AP_preferences`: an optional folder with other model weights.

Every property has a description (the tooltip; ``tests/ui/test_panel.py`` fails on an empty one). Custom
Guidance off: the panel shows, greyed, the loaded model's ``sampler_defaults`` (what the run will use), not
these properties' values; the properties' own defaults are the core's fallbacks
(:mod:`~motionrefit_addon.core.settings`).

Always use attribute access (``scene.motionrefit.seed``): Blender 5.0 removed dict access to
``bpy.props`` values.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..core.affect import CHOICES as AFFECT_CHOICES, DEFAULT_AFFECT
from ..core.settings import (DEFAULT_COORDINATOR_STRENGTH, DEFAULT_GUIDANCE, DEFAULT_KEY_TOLERANCE_CM,
                              DEFAULT_KEY_TOLERANCE_DEG, MAX_VARIATIONS)

#: Quality preset -> DDIM sampling steps (None: the shipped model's default, normally 25).
QUALITY_STEPS: dict[str, int | None] = {"DRAFT": 10, "STANDARD": None, "HIGH": 50}

#: The add-on's top-level package name ("motionrefit_addon", or "bl_ext.<repo>.motionrefit" when
#: installed as an extension); never hard-coded.
ADDON_PACKAGE = __package__.rpartition(".")[0]


class MOTIONREFIT_PG_settings(bpy.types.PropertyGroup):
    """Edit settings stored on the scene."""

    instruction: StringProperty(
        name="Instruction", default="",
        description="What to change, e.g. \"raise the left arm higher\" or \"walk like an old man\"")
    frame_mode: EnumProperty(
        name="Frames", default="ACTION",
        description="Which frames of the active action the edit changes",
        items=[("ACTION", "Whole Action", "Edit every frame of the active action"),
               ("RANGE", "Range", "Edit only frames A..B (inclusive); outside them the new action has the source's "
                "own keys (the one key each side that the range cuts gets its inward handle shortened), so every "
                "frame outside plays exactly as before")])
    # No ``update=`` callbacks and no methods on PropertyGroups: with either, the Blender 4.2 module
    # segfaults at interpreter exit (helpers are module functions below).
    frame_start: IntProperty(name="Start", default=1, description="First frame to edit (inclusive)")
    frame_end: IntProperty(name="End", default=60, description="Last frame to edit (inclusive)")
    seed: IntProperty(name="Seed", default=0, min=0, description="Random seed: the same seed gives the same edit")
    variations: IntProperty(
        name="Variations", default=1, min=1, max=MAX_VARIATIONS,
        description="Candidates one Edit samples together (seeds Seed .. Seed + N - 1), each a new action to "
                    "preview and keep; a variation is the same as a single edit with its seed")
    quality: EnumProperty(
        name="Quality", default="STANDARD",
        description="Sampling steps: fewer are faster, more are smoother (Standard: the model's default)",
        items=[("DRAFT", "Draft", f"{QUALITY_STEPS['DRAFT']} sampling steps: fastest"),
               ("STANDARD", "Standard", "The model's default number of sampling steps"),
               ("HIGH", "High", f"{QUALITY_STEPS['HIGH']} sampling steps: slowest, smoothest")])
    use_custom_sampler: BoolProperty(
        name="Custom Guidance", default=False,
        description="Set guidance and coordinator strength yourself (off: the loaded model's defaults, shown greyed)")
    guidance: FloatProperty(
        name="Guidance", default=DEFAULT_GUIDANCE, min=0.0, soft_max=10.0,
        description="Classifier-free guidance weight: higher follows the instruction more strongly")
    coordinator_strength: FloatProperty(
        name="Coordinator", default=DEFAULT_COORDINATOR_STRENGTH, min=0.0, soft_max=10.0,
        description="Strength of the body-coordinator guidance that keeps the motion natural (0 turns it off)")
    keep_root_path: BoolProperty(
        name="Keep Root Path", default=False,
        description="The character keeps the original's path over the ground (the edit still sets pelvis "
                    "height, facing and the body); for arm or upper-body edits of a clip already placed in a shot")
    clean_feet: BoolProperty(
        name="Clean Up Feet", default=True,
        description="Pin the feet where they are planted in the result, so they do not slide (off: the model's "
                    "feet as they come, the command line's --no-clean-feet)")
    key_tolerance_deg: FloatProperty(
        name="Key Tolerance", default=DEFAULT_KEY_TOLERANCE_DEG, min=0.0, max=90.0, soft_max=5.0, precision=2,
        description="How closely the new keys follow the edit: a bone's rotation may be this many degrees off the "
                    "edit at any frame (fewer keys for a larger value; 0 keys every frame). A bone the edit moves "
                    "less than this keeps its original keys")
    key_tolerance_cm: FloatProperty(
        name="cm", default=DEFAULT_KEY_TOLERANCE_CM, min=0.0, max=100.0, soft_max=5.0, precision=2,
        description="The same for the pelvis location, in centimetres")
    affect: EnumProperty(
        name="Affect", default=DEFAULT_AFFECT,
        description="The body parts the edit may change; every other part follows the source exactly",
        items=[(key, label, "Decided from the instruction (the model's part head, else a word rule); a style "
                            "frees the whole body" if parts is None else
                 "Nothing is locked" if key == "whole_body" else
                 f"Only the {label.lower()} may change; the rest follows the source exactly")
               for key, (label, parts) in AFFECT_CHOICES.items()])


def edit_overrides(settings: MOTIONREFIT_PG_settings) -> dict:
    """What the panel sets on top of the model's defaults, as :class:`~motionrefit_addon.core.settings.EditSettings`
    field names (``None`` = the model's default): ``frames`` (``None``: the whole action), ``seed``,
    ``steps`` (from the quality preset), ``guidance`` and ``coordinator_strength`` (only with Custom
    Guidance), ``keep_root_path``, ``clean_feet``, ``affect``, ``key_tolerance_deg``/``key_tolerance_cm`` (how the result
    is keyed). Root guidance is not on the panel: it follows the model's default."""
    custom = bool(settings.use_custom_sampler)
    ranged = settings.frame_mode == "RANGE"
    return {"frames": (int(settings.frame_start), int(settings.frame_end)) if ranged else None,
            "seed": int(settings.seed), "steps": QUALITY_STEPS[settings.quality],
            "guidance": float(settings.guidance) if custom else None,
            "coordinator_strength": float(settings.coordinator_strength) if custom else None,
            "keep_root_path": bool(settings.keep_root_path), "clean_feet": bool(settings.clean_feet),
            "affect": str(settings.affect),
            "key_tolerance_deg": float(settings.key_tolerance_deg), "key_tolerance_cm": float(settings.key_tolerance_cm)}


class MOTIONREFIT_PG_runtime(bpy.types.PropertyGroup):
    """State of the running edit, on the window manager (not saved)."""

    running: BoolProperty(name="Running", default=False, description="An edit is running")
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR",
                            description="How far the running edit is (0 to 1)")
    status: StringProperty(name="Status", default="", description="What the running edit is doing")
    cancel_requested: BoolProperty(name="Cancel Requested", default=False,
                                   description="Cancel was pressed; the edit stops at its next step")
    last_message: StringProperty(name="Last Result", default="",
                                 description="The whole message of the last edit (the panel shows it shortened)")
    last_message_is_error: BoolProperty(name="Last Result Is Error", default=False,
                                        description="The last edit failed")
    last_label: StringProperty(name="Last Result Label", default="",
                               description="The last result, short enough for the sidebar")


class MOTIONREFIT_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    weights_folder: StringProperty(
        name="Model Folder", subtype="DIR_PATH", default="",
        description="A folder with another manifest.json and model files (empty: the bundled model)")

    def draw(self, _context) -> None:
        self.layout.prop(self, "weights_folder")


def addon_preferences(context) -> MOTIONREFIT_AP_preferences | None:
    """The add-on's preferences, or ``None`` when it was registered without the add-on system."""
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


CLASSES = (MOTIONREFIT_PG_settings, MOTIONREFIT_PG_runtime, MOTIONREFIT_AP_preferences)


def register_properties() -> None:
    bpy.types.Scene.motionrefit = bpy.props.PointerProperty(type=MOTIONREFIT_PG_settings)
    bpy.types.WindowManager.motionrefit_runtime = bpy.props.PointerProperty(type=MOTIONREFIT_PG_runtime)


def unregister_properties() -> None:
    del bpy.types.WindowManager.motionrefit_runtime
    del bpy.types.Scene.motionrefit
