"""``EditSettings``: every setting of one edit, in one frozen value (bpy-free, numpy-free).

Built once per entry point (the panel, ``edit``, ``batch``, ``models.eval``, the bench) from the weights
manifest's ``sampler_defaults`` plus what the user set (:meth:`EditSettings.from_defaults`), checked once
where it is built (types, finite numbers, ranges: :class:`~core.errors.SettingsError` naming the setting),
checked once against the clip (:meth:`EditSettings.validate`: frame range, clip length), passed unchanged
into :meth:`core.engine.Editor.edit` and the sampler, and stored whole in the result's ``meta["settings"]``
(:meth:`EditSettings.as_dict`).

Fields
------
``frames``               ``(first, last)`` inclusive, in the clip's own frame numbers; ``None``: the whole clip.
``seed``                 whole number >= 0: the result is deterministic for a seed.
``steps``                sampling steps (1 .. the schedule's training steps, normally 100).
``guidance``             classifier-free guidance weight ``w`` in ``pred = cond + w (cond - uncond)``;
                         0 is the plain conditional model.
``root_guidance``        the same weight on the 3 root (pelvis) channels only; ``None``: ``guidance``.
``coordinator_strength`` body-part coordinator strength (0 turns it off). Its rule follows the weights'
                         ``constants.coordinator_gradient`` (:mod:`.sampler`): with model v2's rule (``"logit"``)
                         the step is scaled by the noise level, so 1 is about the reference code's scale.
``coordinator_steps``    the last N sampling steps the coordinator guides (model v2's rule: after each of
                         them but the last, which gives the output).
``coordinator_t_max``    the coordinator guides only at diffusion steps ``t <= coordinator_t_max`` (the noise
                         levels it was trained at); ``None``: every step; ``-1``: never.
``clean_feet``           pin planted feet of the result.
``keep_root_path``       the pelvis keeps the source's path over the ground.
``key_tolerance_deg``    how the result is keyed in Blender (:mod:`core.keys`): a bone's rotation may differ this
``key_tolerance_cm``     much (degrees) and its location this much (cm) from the unreduced edit at any frame of the
                         range; a bone that stays this close to the source keeps the source's keys. 0: key every frame.
``affect``               the body parts the edit may change (:data:`core.affect.CHOICES`: ``auto``, the default,
                         decides from the instruction; ``whole_body`` locks nothing); the others follow the source
                         exactly.

Variations (:meth:`core.engine.Editor.edit_variations`) are not a field: a run of ``count`` candidates
(:func:`check_variations`, 1 .. :data:`MAX_VARIATIONS`) is one ``EditSettings`` plus the count, and candidate
``i`` (0-based) is exactly the single edit with :meth:`EditSettings.variation` ``(i)`` (seed ``seed + i``), which is
what each result stores, so any variation can be made again alone.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping

from .errors import ClipTooShortError, FrameRangeError, SettingsError

#: The fallbacks where a weights manifest names no default (the only place these numbers are written).
DEFAULT_STEPS = 25
DEFAULT_GUIDANCE = 2.0
DEFAULT_COORDINATOR_STRENGTH = 0.0
DEFAULT_COORDINATOR_STEPS = 5
#: How far (degrees, cm) the keys written for an edit may stray from its per-frame values (core.keys).
DEFAULT_KEY_TOLERANCE_DEG = 0.5
DEFAULT_KEY_TOLERANCE_CM = 0.5

#: Largest accepted values (far beyond anything useful; they catch typos such as 1e9).
MAX_GUIDANCE = 100.0
MAX_COORDINATOR_STRENGTH = 1000.0
MAX_STEPS = 1000
MAX_SEED = 2 ** 63 - 1
MAX_KEY_TOLERANCE_DEG = 90.0
MAX_KEY_TOLERANCE_CM = 100.0
#: Most candidates one variations run samples (one batched network call per step for all of them).
MAX_VARIATIONS = 8

#: ``sampler_defaults`` keys of a weights manifest that feed the defaults (manifest key = field name).
MANIFEST_KEYS = ("steps", "guidance", "root_guidance", "coordinator_strength", "coordinator_steps",
                 "coordinator_t_max")


def _number(name: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        shown = f"the text {value!r}" if isinstance(value, str) else f"{type(value).__name__} {value!r}"
        raise SettingsError(name, f"{name} must be a number, got {shown}")
    value = float(value)
    if not math.isfinite(value):
        raise SettingsError(name, f"{name} must be a finite number, got {value}")
    _check_range(name, value, lo, hi)
    return value


def _whole(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        shown = f"the text {value!r}" if isinstance(value, str) else f"{type(value).__name__} {value!r}"
        raise SettingsError(name, f"{name} must be a whole number, got {shown}")
    _check_range(name, value, lo, hi)
    return int(value)


def _check_range(name: str, value, lo, hi) -> None:
    if value < lo:
        raise SettingsError(name, f"{name} must be at least {lo:g}, got {value:g}")
    if value > hi:
        raise SettingsError(name, f"{name} must be at most {hi:g}, got {value:g}")


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise SettingsError(name, f"{name} must be true or false, got {type(value).__name__} {value!r}")
    return value


def _affect(value: Any) -> str:
    from .affect import CHOICES, choice_id

    choice = choice_id(value)
    if choice is None:
        shown = f"{value!r}" if isinstance(value, str) else f"{type(value).__name__} {value!r}"
        raise SettingsError("affect", f"affect must be one of {', '.join(CHOICES)}, got {shown}")
    return choice


def _frames(value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        a, b = value
    except (TypeError, ValueError):
        raise FrameRangeError(f"frames must be a pair of whole frame numbers (first, last), got {value!r}") from None
    try:
        a, b = _whole("frames", a, -(2 ** 31), 2 ** 31), _whole("frames", b, -(2 ** 31), 2 ** 31)
    except SettingsError:
        raise FrameRangeError(f"frames must be a pair of whole frame numbers (first, last), got {value!r}") from None
    if a > b:
        raise FrameRangeError(f"frame range {a}..{b} is reversed: the first frame must not come after the last")
    return a, b


@dataclass(frozen=True)
class EditSettings:
    """Every setting of one edit; see the module docstring. Checked when built (:class:`SettingsError`)."""

    frames: tuple[int, int] | None = None
    seed: int = 0
    steps: int = DEFAULT_STEPS
    guidance: float = DEFAULT_GUIDANCE
    root_guidance: float | None = None
    coordinator_strength: float = DEFAULT_COORDINATOR_STRENGTH
    coordinator_steps: int = DEFAULT_COORDINATOR_STEPS
    coordinator_t_max: int | None = None
    clean_feet: bool = True
    keep_root_path: bool = False
    key_tolerance_deg: float = DEFAULT_KEY_TOLERANCE_DEG
    key_tolerance_cm: float = DEFAULT_KEY_TOLERANCE_CM
    affect: str = "auto"

    def __post_init__(self):
        put = object.__setattr__
        put(self, "frames", _frames(self.frames))
        put(self, "seed", _whole("seed", self.seed, 0, MAX_SEED))
        put(self, "steps", _whole("steps", self.steps, 1, MAX_STEPS))
        put(self, "guidance", _number("guidance", self.guidance, 0.0, MAX_GUIDANCE))
        if self.root_guidance is not None:
            put(self, "root_guidance", _number("root_guidance", self.root_guidance, 0.0, MAX_GUIDANCE))
        put(self, "coordinator_strength",
            _number("coordinator_strength", self.coordinator_strength, 0.0, MAX_COORDINATOR_STRENGTH))
        put(self, "coordinator_steps", _whole("coordinator_steps", self.coordinator_steps, 0, MAX_STEPS))
        if self.coordinator_t_max is not None:
            put(self, "coordinator_t_max", _whole("coordinator_t_max", self.coordinator_t_max, -1, MAX_STEPS))
        put(self, "clean_feet", _flag("clean_feet", self.clean_feet))
        put(self, "keep_root_path", _flag("keep_root_path", self.keep_root_path))
        put(self, "key_tolerance_deg", _number("key_tolerance_deg", self.key_tolerance_deg, 0.0, MAX_KEY_TOLERANCE_DEG))
        put(self, "key_tolerance_cm", _number("key_tolerance_cm", self.key_tolerance_cm, 0.0, MAX_KEY_TOLERANCE_CM))
        put(self, "affect", _affect(self.affect))

    # -- building --------------------------------------------------------------------------------
    @classmethod
    def from_defaults(cls, defaults: Mapping[str, Any] | None = None, **overrides) -> "EditSettings":
        """Settings from a manifest's ``sampler_defaults`` (keys :data:`MANIFEST_KEYS`; ``None`` or absent:
        the fallback) with ``overrides`` (field names; ``None`` = keep the default) on top.

        A bad value in ``defaults`` raises :class:`SettingsError` saying it came from the weights'
        ``sampler_defaults``; a bad override names the setting."""
        known = {f.name for f in fields(cls)}
        unknown = set(overrides) - known
        if unknown:
            raise TypeError(f"unknown edit setting(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(known))})")
        base = {k: v for k, v in (defaults or {}).items() if k in MANIFEST_KEYS and v is not None}
        try:
            settings = cls(**base)
        except SettingsError as exc:
            raise SettingsError(exc.name, f"the weights' sampler_defaults are invalid: {exc}") from None
        return settings.replace(**{k: v for k, v in overrides.items() if v is not None})

    def replace(self, **changes) -> "EditSettings":
        """A copy with ``changes`` (checked again, like a new value)."""
        return replace(self, **changes) if changes else self

    def variation(self, index: int) -> "EditSettings":
        """The settings of candidate ``index`` (0-based) of a variations run: seed ``seed + index``, all else
        the same. A single edit with these settings gives that candidate again."""
        index = _whole("variation", index, 0, MAX_VARIATIONS - 1)
        if self.seed + index > MAX_SEED:
            raise SettingsError("seed", f"seed {self.seed} leaves no room for {index + 1} variations (seeds "
                                        f"seed .. seed + {index} must stay at most {MAX_SEED}): use a smaller seed")
        return self.replace(seed=self.seed + index) if index else self

    # -- checking against the clip ----------------------------------------------------------------
    def validate(self, clip, *, schedule_steps: int | None = None) -> tuple[int, int] | None:
        """Check the settings against ``clip`` (a :class:`~core.clip.Clip`): it spans one model window, the
        frame range lies inside it, and (with ``schedule_steps``) ``steps`` does not exceed the noise
        schedule's training steps. Returns the frame range as inclusive clip indices (``None``: whole clip).

        Raises :class:`ClipTooShortError`, :class:`FrameRangeError` or :class:`SettingsError`."""
        from .axes import MODEL_FPS
        from .resample import resampled_length
        from .windows import WINDOW

        if schedule_steps is not None:
            self.validate_steps(schedule_steps)
        if resampled_length(clip.num_frames, clip.fps, MODEL_FPS) < WINDOW:
            need = min_frames(clip.fps)
            seconds = (WINDOW - 1) / MODEL_FPS
            raise ClipTooShortError(
                f"the clip is too short to edit: {clip.num_frames} frames at {clip.fps:g} fps "
                f"({clip.duration:.2f} s); the model needs at least {WINDOW} frames at {MODEL_FPS:g} fps = "
                f"{seconds:g} s, i.e. {need} frames at {clip.fps:g} fps. Use a longer action or frame range.")
        if self.frames is None:
            return None
        a, b = self.frames
        first, last = clip.start_frame, clip.start_frame + clip.num_frames - 1
        if a < first or b > last:
            raise FrameRangeError(f"frame range {a}..{b} lies outside the clip, which has frames {first}..{last}")
        return a - first, b - first

    def validate_steps(self, schedule_steps: int) -> None:
        """:class:`SettingsError` unless ``steps`` fits a noise schedule of ``schedule_steps`` training steps."""
        if self.steps > schedule_steps:
            raise SettingsError("steps", f"steps must be between 1 and {schedule_steps} for these weights "
                                         f"(their noise schedule has {schedule_steps} steps), got {self.steps}")

    # -- storing -----------------------------------------------------------------------------------
    @property
    def effective_root_guidance(self) -> float:
        """The guidance weight on the root channels (``root_guidance``, or ``guidance`` when ``None``)."""
        return self.guidance if self.root_guidance is None else self.root_guidance

    def as_dict(self) -> dict:
        """Plain JSON-able dict of every field (``frames`` as ``[first, last]`` or ``None``)."""
        d = asdict(self)
        d["frames"] = None if self.frames is None else [int(self.frames[0]), int(self.frames[1])]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EditSettings":
        """The inverse of :meth:`as_dict` (unknown keys raise ``TypeError``). A dict stored before the body-part
        lock existed (no ``affect``) reads as ``affect="whole_body"``: what those edits ran with."""
        d = dict(d)
        d.setdefault("affect", "whole_body")
        if d.get("frames") is not None:
            d["frames"] = tuple(d["frames"])
        return cls(**d)


def check_variations(count: Any) -> int:
    """The number of candidates of a variations run, checked: a whole number 1 .. :data:`MAX_VARIATIONS`
    (:class:`SettingsError` naming ``variations`` otherwise)."""
    return _whole("variations", count, 1, MAX_VARIATIONS)


def min_frames(fps: float) -> int:
    """Frames a clip at ``fps`` needs to span one model window (1.5 s)."""
    from .axes import MODEL_FPS
    from .resample import resampled_length
    from .windows import WINDOW

    n = int(math.ceil((WINDOW - 1) / MODEL_FPS * fps - 1e-6)) + 1
    while resampled_length(n, fps, MODEL_FPS) < WINDOW:
        n += 1
    return n
