"""The bpy-free editing engine: ``edit(clip, instruction) -> Clip``.

Pipeline (all numpy + onnxruntime; the add-on never imports torch)::

    clip (any fps, the user's skeleton)
      -> keypoints (F, 28, 3) full rate                       core/fk.py
      -> resample to MODEL_FPS (10)                           core/resample.py
      -> Affect: the parts the edit may change                core/affect.py (part head / word rule)
      -> edit_keypoints (windows, DDIM, CFG, coordinator)     core/sampler.py + onnxruntime
         with the other parts held at every step              core/affect.py hold_denoise_fn
      -> back to the clip's rate + the original's full-rate detail where nothing changed
      -> foot-contact cleanup (planted feet pinned)           core/contacts.py
      -> fit_rotations onto the clip's own skeleton           core/fit.py (fingers/jaw from the original;
                                                              held parts: the source's own rotations)
      -> temporal splice: frames outside ``frames`` are the original's keys exactly
      -> Clip (same fps, skeleton, start_frame as the input)

:class:`Editor` owns the onnxruntime sessions and the text encoder (created once from the weights
manifest, :func:`core.weights.load_manifest`) and caches text embeddings; :func:`edit` uses a
module-level default editor per weights folder; :func:`edit_variations` samples up to 8 candidates
(seeds ``seed .. seed + N - 1``) in one batched sampler run. Every setting of an edit is one
:class:`~core.settings.EditSettings` (``Editor.settings(...)`` builds it on the manifest's defaults),
checked against the clip once and stored whole in the result's ``meta["settings"]``. Every failure is an
:class:`EditError` subclass (:mod:`core.errors`) with a message that says what is wrong and how to fix
it; the input clip is never modified (clips are immutable). Cancelling raises :class:`Cancelled`.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import quaternion as Q
from .axes import MODEL_FPS, UP_AXIS
from .canonical import heading, yaw_matrix
from .clip import Clip
from .contacts import ContactSettings, clean_foot_contacts
from .fk import keypoints as clip_keypoints
from .resample import resample_keypoints

from .errors import (Cancelled, ClipTooShortError, EditError, FrameRangeError, InstructionError,  # noqa: F401
                     ModelOutputError, SettingsError, WeightsUnavailableError, cancel_check, raise_if_cancelled)
from .settings import (MAX_VARIATIONS, EditSettings, check_variations,  # noqa: F401  (MAX_VARIATIONS, min_frames:
                       min_frames)                                       # part of this module's API)

#: Soft weight of the original's full-rate detail: exp(-0.5 (change / DETAIL_SIGMA_M)^2).
DETAIL_SIGMA_M = 0.05
#: Time scale (s) turning a pelvis velocity change into a displacement for the detail weight.
PELVIS_SECONDS = 0.2
#: Seam cross-fade (seconds, keypoint space) at the inner ends of a temporal edit.
SEAM_SECONDS = 0.2
DEFAULT_THREADS = 2

ProgressFn = Callable[[float, str], None]


def check_instruction(instruction: Any) -> str:
    """The stripped instruction; :class:`InstructionError` if it is not a non-blank string."""
    if not isinstance(instruction, str):
        raise InstructionError(f"the instruction must be text, got {type(instruction).__name__} {instruction!r}")
    text = instruction.strip()
    if not text:
        raise InstructionError("the instruction is empty: type what should change, e.g. 'raise the left arm higher'")
    return text


# ----------------------------------------------------------------------------------------------
# Full-rate reconstruction (pure functions, testable without a model)
# ----------------------------------------------------------------------------------------------
def _heading_turn(original_model: np.ndarray, edited_model: np.ndarray) -> np.ndarray:
    """``(L,)`` radians the edited body is turned about +Y relative to the original, per frame."""
    turn = heading(edited_model) - heading(original_model)
    return np.unwrap((turn + np.pi) % (2.0 * np.pi) - np.pi)


def hold_root_path(original: np.ndarray, edited: np.ndarray) -> np.ndarray:
    """Edited keypoints ``(F, 28, 3)`` (any rate, frame-aligned with ``original``) shifted frame by frame
    along the ground so that the pelvis follows the original's ground path (model-space x and z); the
    pelvis height, the heading and the whole body relative to the pelvis stay the edit's. For edits that
    should not change where the character goes (an arm, the upper body) on clips already laid out in a shot."""
    edited = np.asarray(edited, dtype=np.float64)
    shift = np.asarray(original, dtype=np.float64)[:, 0, :] - edited[:, 0, :]
    shift[:, UP_AXIS] = 0.0
    return edited + shift[:, None, :]


def detail_weights(original_model: np.ndarray, edited_model: np.ndarray, sigma: float = DETAIL_SIGMA_M) -> np.ndarray:
    """``(L, 28)`` weights in (0, 1]: how little each keypoint changed in the edit at the model rate.

    Change is measured relative to the pelvis and in each body's own heading (so a body that drifts
    or turns as a whole keeps its limbs' detail); the pelvis's own change is the difference of its
    velocities (in each body's heading) times :data:`PELVIS_SECONDS`. ``w = exp(-0.5 (change / sigma)^2)``."""
    orig = np.asarray(original_model, np.float64)
    edit = np.asarray(edited_model, np.float64)
    turn = _heading_turn(orig, edit)
    # the edited limbs, turned back into the original's heading, relative to each pelvis
    local_edit = np.einsum("fij,fkj->fki", yaw_matrix(-turn), edit[:, 1:] - edit[:, :1])
    change = np.empty(orig.shape[:2])
    change[:, 1:] = np.linalg.norm(local_edit - (orig[:, 1:] - orig[:, :1]), axis=-1)
    # pelvis: how differently it moves, in each body's own heading, over PELVIS_SECONDS (a body
    # that keeps its path, or drifts/turns as a whole, has not changed its pelvis motion)
    v_orig = np.gradient(orig[:, 0], axis=0) * MODEL_FPS
    v_edit = np.einsum("fij,fj->fi", yaw_matrix(-turn), np.gradient(edit[:, 0], axis=0) * MODEL_FPS)
    change[:, 0] = np.linalg.norm(v_edit - v_orig, axis=-1) * PELVIS_SECONDS
    return np.exp(-0.5 * (change / sigma) ** 2)


def upsample_smooth(seq: np.ndarray, fps: float, new_fps: float, length: int) -> np.ndarray:
    """Catmull-Rom (C1) resampling of ``(L, ...)`` model-rate arrays to ``length`` frames at ``new_fps``.

    Unlike linear interpolation it has no velocity kinks at every model frame (every third frame at
    30 fps). Frame ``k`` is at time ``k / new_fps``; samples past the end hold the last frame."""
    seq = np.asarray(seq, dtype=np.float64)
    n = seq.shape[0]
    if n == 1:
        return np.repeat(seq, length, axis=0)
    t = np.clip(np.arange(length) * (fps / new_fps), 0.0, n - 1)
    i1 = np.minimum(np.floor(t).astype(int), n - 2)
    u = (t - i1).reshape((-1,) + (1,) * (seq.ndim - 1))
    p0 = seq[np.maximum(i1 - 1, 0)]
    p1, p2 = seq[i1], seq[i1 + 1]
    p3 = seq[np.minimum(i1 + 2, n - 1)]
    return 0.5 * (2.0 * p1 + (p2 - p0) * u + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u ** 2
                  + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u ** 3)


def restore_full_rate(original_full: np.ndarray, fps: float, original_model: np.ndarray,
                      edited_model: np.ndarray, sigma: float = DETAIL_SIGMA_M) -> tuple[np.ndarray, np.ndarray]:
    """Edited keypoints at the clip's rate with the original's full-rate detail added back.

    ``original_full (F, 28, 3)`` at ``fps``; ``original_model``/``edited_model`` ``(L, 28, 3)`` at
    :data:`MODEL_FPS` (``original_model`` sampled from ``original_full``). The residual
    ``original_full - upsample(original_model)`` (what 10 fps cannot represent) is added to
    ``upsample(edited_model)`` (:func:`upsample_smooth`) per keypoint, weighted by
    :func:`detail_weights` (upsampled) and turned with the body if the edit changed its heading.
    Where nothing changed the result is ``original_full`` (to rounding). Returns ``(keypoints (F, 28, 3), weights (F, 28))``."""
    original_full = np.asarray(original_full, np.float64)
    n = original_full.shape[0]
    up_orig = upsample_smooth(original_model, MODEL_FPS, fps, n)
    up_edit = upsample_smooth(edited_model, MODEL_FPS, fps, n)
    w = resample_keypoints(detail_weights(original_model, edited_model, sigma), MODEL_FPS, fps, length=n)
    # the residual follows the body if the edit turned it (about +Y)
    turn = resample_keypoints(_heading_turn(original_model, edited_model), MODEL_FPS, fps, length=n)
    residual = np.einsum("fij,fkj->fki", yaw_matrix(turn), original_full - up_orig)
    return up_edit + w[..., None] * residual, w


def model_rate_length(clip: Clip) -> int:
    """Model-rate frames covering the whole clip (the last one is the clip's last frame)."""
    return int(np.ceil(clip.duration * MODEL_FPS - 1e-6)) + 1


def model_edit_mask(clip: Clip, indices: tuple[int, int] | None, length: int) -> np.ndarray | None:
    """Model-rate frames ``(length,)`` bool whose times fall inside the temporal edit ``indices``
    (inclusive clip frames); ``None`` for the whole clip. The sampler fades its edit in and out
    *inside* this mask, so the edit has faded back to the original at the range's ends."""
    if indices is None:
        return None
    ia, ib = indices
    if ia == 0 and ib == clip.num_frames - 1:
        return None
    t = np.arange(length) / MODEL_FPS
    mask = (t >= ia / clip.fps - 1e-9) & (t <= ib / clip.fps + 1e-9)
    if not mask.any():  # a range shorter than one model frame: take the nearest model frame
        mask[int(np.clip(round(0.5 * (ia + ib) / clip.fps * MODEL_FPS), 0, length - 1))] = True
    return mask


def seam_weights(num_frames: int, fps: float, indices: tuple[int, int] | None,
                 seam_seconds: float = SEAM_SECONDS) -> np.ndarray:
    """``(F,)`` weight of the edit per clip frame: 0 outside ``indices`` (inclusive), 1 inside, with a
    cosine ramp of ``seam_seconds`` (capped at a third of the range) *inside* each end of the range
    that touches unedited frames."""
    weight = np.ones(num_frames)
    if indices is None:
        return weight
    ia, ib = indices
    weight[:] = 0.0
    weight[ia:ib + 1] = 1.0
    run = ib - ia + 1
    ramp = int(min(round(seam_seconds * fps), max(run // 3, 1)))
    if ramp > 0:
        i = np.arange(1, ramp + 1)
        w = 0.5 - 0.5 * np.cos(np.pi * i / (ramp + 1))
        if ia > 0:
            weight[ia:ia + ramp] = np.minimum(weight[ia:ia + ramp], w)
        if ib < num_frames - 1:
            weight[ib - ramp + 1:ib + 1] = np.minimum(weight[ib - ramp + 1:ib + 1], w[::-1])
    return weight


def splice_temporal(original: Clip, edited: Clip, indices: tuple[int, int] | None) -> Clip:
    """``edited`` inside ``indices`` (inclusive), ``original``'s exact keys (rotations and root)
    outside. (The seams are blended before the fit, in keypoint space: see :meth:`Editor.reconstruct`;
    blending rotations here could swing limbs through other poses when two rotations that give
    similar positions differ in twist.)"""
    if indices is None:
        return edited
    ia, ib = indices
    rot = np.array(edited.rotations)
    root = np.array(edited.root_positions)
    rot[:ia] = original.rotations[:ia]
    rot[ib + 1:] = original.rotations[ib + 1:]
    root[:ia] = original.root_positions[:ia]
    root[ib + 1:] = original.root_positions[ib + 1:]
    # keep quaternion signs continuous with the copied original keys
    rot[ia:ib + 1] = Q.make_continuous(np.concatenate([original.rotations[max(ia - 1, 0):ia], rot[ia:ib + 1]]),
                                       axis=0)[min(ia, 1):]
    return edited.with_(rotations=rot, root_positions=root)


# ----------------------------------------------------------------------------------------------
# The editor
# ----------------------------------------------------------------------------------------------
@dataclass
class EditStats:
    """What the last edit did: per-stage seconds, network calls, contact corrections."""

    stages: dict[str, float] = field(default_factory=dict)
    denoiser_calls: int = 0
    coordinator_calls: int = 0
    model_frames: int = 0
    windows_sampled: int = 0
    max_contact_correction_m: float = 0.0
    #: candidates sampled together (variations; 1 for one edit). Network calls are batched calls (each
    #: serves every candidate); the reconstruction stages (detail, contacts, fit) are summed over them.
    candidates: int = 1

    def as_dict(self) -> dict:
        return {"stages": dict(self.stages), "denoiser_calls": self.denoiser_calls,
                "coordinator_calls": self.coordinator_calls, "model_frames": self.model_frames,
                "windows_sampled": self.windows_sampled,
                "max_contact_correction_m": self.max_contact_correction_m, "candidates": self.candidates}


class Editor:
    """The networks, loaded once: ``Editor(weights=None, threads=2).edit(clip, instruction, settings)``.

    ``weights``: a weights folder (``manifest.json`` + files; default: the add-on's shipped
    ``weights/``) or a loaded :class:`core.weights.Manifest`. Sessions use ``threads`` intra-op
    threads (bounded; inter-op 1). Raises :class:`WeightsUnavailableError` if the weights are
    missing, altered (sha256), without a trained denoiser, fail to load, or their manifest's
    constants or ``sampler_defaults`` are invalid. ``text=False`` skips the text encoder (callers that
    bring their own embeddings and call the network functions directly).

    ``default_settings``: the manifest's ``sampler_defaults`` as :class:`EditSettings`;
    :meth:`settings` builds an edit's settings on top of them. ``scheduler``: the manifest's sampler kind
    (``sampler_defaults.sampler``, default DDIM) over its noise schedule.
    """

    def __init__(self, weights: str | Path | Any | None = None, *, threads: int = DEFAULT_THREADS,
                 text: bool = True):
        from . import weights as W
        from .diffusion import NoiseSchedule
        from .normalize import Normalizer
        from .schedulers import DEFAULT_SCHEDULER, make_scheduler
        from .text import TextEncoder

        try:
            manifest = weights if isinstance(weights, W.Manifest) else W.load_manifest(weights)
            if not manifest.has("denoiser"):
                raise WeightsUnavailableError(
                    f"the weights in {manifest.folder} have no trained denoiser yet (model_version "
                    f"{manifest.model_version!r}): export one with `python -m exporter all --checkpoints DIR "
                    f"--out motionrefit_addon/weights` or install a release of the extension that ships it")
        except W.WeightsError as exc:
            raise WeightsUnavailableError(str(exc)) from exc
        where = manifest.folder / W.MANIFEST_NAME
        const = manifest.constants
        try:
            diffusion = dict(const["diffusion"])
            self.prediction = str(diffusion.pop("prediction", "x0"))
            self.schedule = NoiseSchedule.from_dict(diffusion)
            self.scheduler = make_scheduler(manifest.sampler_defaults.get("sampler") or DEFAULT_SCHEDULER,
                                            self.schedule)
            self.normalizer = Normalizer.from_dict(const["normalizer"])
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsUnavailableError(f"{where}: invalid constants ({exc}); re-export the weights with "
                                          f"`python -m exporter all` or reinstall the extension") from None
        try:
            self.default_settings = EditSettings.from_defaults(manifest.sampler_defaults)
            self.default_settings.validate_steps(self.schedule.num_steps)
        except SettingsError as exc:
            raise WeightsUnavailableError(f"{where}: {exc}; fix sampler_defaults there or reinstall the "
                                          f"extension's weights") from None
        try:
            self.text_encoder = TextEncoder.from_manifest(manifest, threads=threads) if text else None
            self.denoiser = W.open_session(manifest.path("denoiser"), threads=threads)
            self.coordinator = (W.open_session(manifest.path("coordinator"), threads=threads)
                                if manifest.has("coordinator") else None)
            part_head = W.open_session(manifest.path("part_head"), threads=1) if manifest.has("part_head") else None
        except W.WeightsError as exc:
            raise WeightsUnavailableError(str(exc)) from exc
        self.part_head = None    # Affect = Auto: the part head's probabilities, else the word rule
        if part_head is not None:
            from .affect import PartHead
            try:
                self.part_head = PartHead(part_head, const.get("edit_parts"), where=str(where))
            except ValueError as exc:
                raise WeightsUnavailableError(f"{exc}; re-export the weights with `python -m exporter all`") from None
        self.manifest = manifest
        #: what the coordinator graph's ``grad`` is of, and so the sampler's guidance rule (``core.sampler``)
        self.coordinator_gradient = manifest.coordinator_gradient
        self._denoiser_inputs = [i.name for i in self.denoiser.get_inputs()]
        self._coord_batch = None
        if self.coordinator is not None:
            shape = self.coordinator.get_inputs()[0].shape
            self._coord_batch = shape[0] if isinstance(shape[0], int) else None
        self._text_cache: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self.stats = EditStats()

    def settings(self, **overrides) -> EditSettings:
        """:class:`EditSettings` on this model's defaults with ``overrides`` (field names; ``None`` = the
        default). Raises :class:`SettingsError` naming a bad setting (``steps`` beyond the noise schedule's
        training steps included)."""
        settings = self.default_settings.replace(**{k: v for k, v in overrides.items() if v is not None})
        settings.validate_steps(self.schedule.num_steps)
        return settings

    @property
    def model_version(self) -> str:
        return self.manifest.model_version

    # -- network functions handed to the sampler -------------------------------------------------
    def embed(self, instruction: str) -> np.ndarray:
        """``(384,)`` float32 embedding of the (stripped) instruction, cached per text."""
        return self._embed_checked(check_instruction(instruction))

    def _embed_checked(self, text: str) -> np.ndarray:
        if text not in self._text_cache:
            if self.text_encoder is None:
                raise WeightsUnavailableError("this Editor was opened without its text encoder (text=False)")
            self._text_cache[text] = self.text_encoder.embed([text])[0]
        return self._text_cache[text]

    def denoise_fn(self, x_t, original, t, text, progress) -> np.ndarray:
        """One batched onnxruntime call (cond + uncond rows); see :mod:`core.sampler`."""
        feeds = {"x_t": x_t, "original": original, "t": t, "text": text, "progress": progress}
        out = self.denoiser.run(["prediction"], {k: np.ascontiguousarray(feeds[k], dtype=np.float32)
                                                 for k in self._denoiser_inputs})[0]
        self.stats.denoiser_calls += 1
        if not np.isfinite(out).all():
            raise ModelOutputError("the denoiser returned non-finite values (NaN/inf); the weights may be "
                                   "corrupt or the input out of range: reinstall the extension's weights")
        return out

    def coordinator_grad_fn(self, x, t):
        """``(score (B,), grad (B,16,84))`` from the coordinator graph (looped if it has a fixed batch)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        t = np.ascontiguousarray(t, dtype=np.float32)
        if self._coord_batch not in (None, x.shape[0]):
            parts = [self.coordinator_grad_fn(x[i:i + 1], t[i:i + 1]) for i in range(x.shape[0])]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        score, grad = self.coordinator.run(["score", "grad"], {"x": x, "t": t})
        self.stats.coordinator_calls += 1
        if not (np.isfinite(score).all() and np.isfinite(grad).all()):
            raise ModelOutputError("the coordinator returned non-finite values (NaN/inf); set the coordinator "
                                   "strength to 0 or reinstall the extension's weights")
        return score, grad

    def affect(self, instruction: str, choice: str = "auto"):
        """The :class:`core.affect.Affect` of an edit: the parts ``instruction`` may change under ``choice``
        (Auto: this model's part head when it ships one, else the word rule)."""
        from .affect import resolve_affect

        text = check_instruction(instruction)
        head = self.part_head if self.text_encoder is not None else None
        return resolve_affect(choice, text, embedding=self._embed_checked(text) if head is not None else None,
                              part_head=head)

    # -- the edit ---------------------------------------------------------------------------------
    def edit(self, clip: Clip, instruction: str, settings: EditSettings | None = None, *,
             progress: ProgressFn | None = None, cancel=None) -> Clip:
        """Edit ``clip`` by ``instruction`` with ``settings`` (default: :attr:`default_settings`); see :func:`edit`."""
        return self._edit_batch(clip, instruction, settings, 1, progress, cancel)[0]

    def edit_variations(self, clip: Clip, instruction: str, settings: EditSettings | None, count: int, *,
                        progress: ProgressFn | None = None, cancel=None) -> list[Clip]:
        """``count`` (1 .. :data:`~core.settings.MAX_VARIATIONS`) candidate edits of ``clip`` sampled in one
        batched run; see :func:`edit_variations`. Returns the Clips in order (variation 1 first)."""
        count = check_variations(count)
        results = self._edit_batch(clip, instruction, settings, count, progress, cancel)
        return [r.with_(meta={**r.meta, "variation": i + 1, "variations": count}) for i, r in enumerate(results)]

    def _edit_batch(self, clip: Clip, instruction: str, settings: EditSettings | None, count: int,
                    progress: ProgressFn | None, cancel) -> list[Clip]:
        """The edit pipeline for ``count`` candidates (seeds ``settings.seed + i``): one batched sampler run,
        then the reconstruction per candidate."""
        from .affect import held_keypoints, hold_coordinator_grad_fn, hold_denoise_fn
        from .sampler import edit_keypoints_batch

        text = check_instruction(instruction)
        if not isinstance(clip, Clip):
            raise EditError(f"edit() needs a Clip, got {type(clip).__name__}")
        settings = self.default_settings if settings is None else settings
        if not isinstance(settings, EditSettings):
            raise TypeError(f"settings must be an EditSettings (Editor.settings(...)), got {type(settings).__name__}")
        indices = settings.validate(clip, schedule_steps=self.schedule.num_steps)
        if settings.coordinator_strength != 0.0 and self.coordinator is None:
            settings = settings.replace(coordinator_strength=0.0)  # no coordinator shipped: plain guidance
        candidates = [settings.variation(i) for i in range(count)]   # SettingsError if the seeds run out
        is_cancelled = cancel_check(cancel)
        report = progress or (lambda fraction, stage: None)

        def checkpoint():
            raise_if_cancelled(is_cancelled)

        with self._lock:
            self.stats = stats = EditStats(candidates=count)
            t0 = time.perf_counter()
            checkpoint()
            report(0.0, "keypoints")
            full = clip_keypoints(clip)
            length = model_rate_length(clip)
            model_kp = resample_keypoints(full, clip.fps, MODEL_FPS, length=length)
            mask = model_edit_mask(clip, indices, length)
            stats.model_frames = length
            stats.stages["keypoints_s"] = time.perf_counter() - t0

            t1 = time.perf_counter()
            embedding = self._embed_checked(text)
            affect = self.affect(text, settings.affect)
            keep = held_keypoints(affect.held)
            denoise_fn = self.denoise_fn
            coordinator_fn = (self.coordinator_grad_fn if (self.coordinator is not None
                                                           and settings.coordinator_strength != 0.0) else None)
            if keep.any():   # the held parts are the source at every step (every candidate's rows alike)
                denoise_fn = hold_denoise_fn(denoise_fn, keep, self.schedule, self.prediction)
                if coordinator_fn is not None:
                    coordinator_fn = hold_coordinator_grad_fn(coordinator_fn, keep)
            stats.stages["text_s"] = time.perf_counter() - t1

            def on_step(done: int, total: int) -> None:
                report(min(0.9, 0.02 + 0.88 * done / max(total, 1)), "denoising")

            t2 = time.perf_counter()
            edited_models = edit_keypoints_batch(
                model_kp, embedding, denoise_fn, coordinator_fn, self.normalizer, settings, count, edit_frames=mask,
                scheduler=self.scheduler, prediction=self.prediction, coordinator_gradient=self.coordinator_gradient,
                progress=on_step, cancel=is_cancelled)
            stats.stages["sampler_s"] = time.perf_counter() - t2
            stats.windows_sampled = stats.denoiser_calls // settings.steps
            if not np.isfinite(edited_models).all():
                raise ModelOutputError("the edit produced non-finite keypoints; try another seed or reinstall the weights")
            results = []
            for i, edited_model in enumerate(edited_models):
                checkpoint()
                report(0.9 + 0.1 * i / count, "fitting" if count == 1 else f"fitting {i + 1}/{count}")
                part = EditStats()
                results.append(self.reconstruct(clip, model_kp, edited_model, indices,
                                                 clean_feet=settings.clean_feet, full_keypoints=full, stats=part,
                                                 checkpoint=checkpoint, keep_root_path=settings.keep_root_path,
                                                 hold=affect.held))
                for key, seconds in part.stages.items():   # reconstruction stages: summed over the candidates
                    stats.stages[key] = stats.stages.get(key, 0.0) + seconds
                stats.max_contact_correction_m = max(stats.max_contact_correction_m, part.max_contact_correction_m)
            stats.stages["total_s"] = time.perf_counter() - t0
        out = []
        for result, candidate in zip(results, candidates):
            meta = dict(clip.meta)
            meta.update({"instruction": text, "model_version": self.model_version, "settings": candidate.as_dict(),
                         "affect_parts": ",".join(affect.parts), "affect": affect.as_dict()})
            out.append(result.with_(meta=meta))
        report(1.0, "done")
        return out

    @staticmethod
    def reconstruct(clip: Clip, original_model: np.ndarray, edited_model: np.ndarray,
                    indices: tuple[int, int] | None, *, clean_feet: bool = True,
                    full_keypoints: np.ndarray | None = None, stats: EditStats | None = None,
                    checkpoint: Callable[[], None] | None = None, fit_iterations: int | None = None,
                    restore_detail: bool = True, keep_root_path: bool = False,
                    hold: tuple[str, ...] = ()) -> Clip:
        """Model-rate edited keypoints -> a Clip at the clip's own rate and skeleton.

        ``hold``: body parts (:data:`core.skeleton.EDIT_PARTS` names, legs and root together) that follow
        ``clip`` exactly: the fit keeps their joints' own local rotations at every frame (and the root
        positions when ``"root"`` is held; then the held keypoints' targets are the source's too).

        Detail restoration (:func:`restore_full_rate`), with ``keep_root_path`` the original's ground
        path (:func:`hold_root_path`, at the clip's rate), foot-contact cleanup (inside the edited range), :func:`core.fit.fit_rotations` onto ``clip.skeleton`` with ``clip`` as reference
        (fingers/jaw kept), then :func:`splice_temporal`. ``original_model``/``edited_model`` are
        ``(L, 28, 3)`` at :data:`MODEL_FPS` with ``L = model_rate_length(clip)``. ``restore_detail=False``
        skips the detail restoration (plain upsampling; for measurements)."""
        from .fit import fit_rotations

        stats = stats if stats is not None else EditStats()
        t0 = time.perf_counter()
        full = clip_keypoints(clip) if full_keypoints is None else full_keypoints
        if restore_detail:
            target, _ = restore_full_rate(full, clip.fps, original_model, edited_model)
        else:
            target = upsample_smooth(edited_model, MODEL_FPS, clip.fps, clip.num_frames)
        weight = seam_weights(clip.num_frames, clip.fps, indices)
        if indices is not None:  # outside: the original exactly; seams: cross-faded in keypoint space
            target = full + weight[:, None, None] * (target - full)
        if keep_root_path:
            target = hold_root_path(full, target)
        hold_joints = None
        if hold:
            from .affect import closed_parts, held_joints, held_keypoints

            hold = closed_parts(hold)
            hold_joints = held_joints(hold)
            if "root" in hold:   # every held joint hangs off the source's pelvis: its world positions are the source's
                kp_mask = held_keypoints(hold)
                target = np.array(target)
                target[:, kp_mask] = full[:, kp_mask]
        stats.stages["detail_s"] = time.perf_counter() - t0
        if clean_feet and "legs" not in hold:   # held legs are the source's own feet
            t1 = time.perf_counter()
            frame_mask = None if indices is None else weight > 0.0
            target, info = clean_foot_contacts(target, clip.fps, clip.skeleton, ContactSettings(), frame_mask)
            stats.max_contact_correction_m = info["max_correction_m"]
            stats.stages["contacts_s"] = time.perf_counter() - t1
        if checkpoint is not None:
            checkpoint()
        t2 = time.perf_counter()
        kwargs = {"reference": clip, "fps": clip.fps, "hold_joints": hold_joints}
        if fit_iterations is not None:
            kwargs["iterations"] = fit_iterations
        fitted = fit_rotations(target, clip.skeleton, **kwargs)
        stats.stages["fit_s"] = time.perf_counter() - t2
        if not (np.isfinite(fitted.rotations).all() and np.isfinite(fitted.root_positions).all()):
            raise ModelOutputError("the rotation fit produced non-finite values")
        fitted = clip.with_(rotations=fitted.rotations, root_positions=fitted.root_positions)
        return splice_temporal(clip, fitted, indices)


_EDITORS: dict[Any, Editor] = {}
_EDITORS_LOCK = threading.Lock()


def get_editor(weights: str | Path | Any | None = None, *, threads: int = DEFAULT_THREADS) -> Editor:
    """The cached :class:`Editor` for ``weights`` (a folder, a Manifest, an Editor or None)."""
    if isinstance(weights, Editor):
        return weights
    key = (str(Path(weights).resolve()) if isinstance(weights, (str, Path)) else
           (str(weights.folder) if weights is not None else None), threads)
    with _EDITORS_LOCK:
        editor = _EDITORS.get(key)
        if editor is None:
            editor = Editor(weights, threads=threads)
            _EDITORS[key] = editor
        return editor


def clear_editors() -> None:
    """Forget the cached editors (e.g. after the weights folder changed)."""
    with _EDITORS_LOCK:
        _EDITORS.clear()


def edit(clip: Clip, instruction: str, settings: EditSettings | None = None, *, weights=None,
         progress: ProgressFn | None = None, cancel=None) -> Clip:
    """Edit ``clip`` (any fps, any SMPL-X-tree skeleton) by a text ``instruction``; returns a new Clip.

    * ``settings``: one :class:`~core.settings.EditSettings` (frame range, seed, steps, guidance, root
      guidance, coordinator, clean feet, keep root path, affect); build it on the model's defaults with
      ``get_editor(weights).settings(seed=3, frames=(20, 80), ...)``; ``None``: the model's defaults.
      ``frames=(first, last)`` is inclusive, in the clip's own frame numbers (``clip.start_frame``
      based): only those frames change, every frame outside is the original's keys exactly. The result
      is deterministic for a seed. ``keep_root_path``: the pelvis keeps the original's ground path
      (:func:`hold_root_path`); the edit still sets its height, heading and the body around it.
      ``affect``: the body parts the edit may change (:mod:`core.affect`; ``"auto"`` decides from the
      instruction); every other part follows the source exactly, held while sampling and at full rate.
    * ``progress(fraction in [0, 1], stage: str)`` is called as the edit advances; ``cancel`` is a
      callable returning True or a ``threading.Event`` (checked before every denoising step and
      between stages) and raises :class:`Cancelled`.
    * ``weights``: weights folder / Manifest / :class:`Editor` (default: the shipped weights).

    The result has the input's fps, skeleton and start_frame; ``meta`` records the instruction, the
    model version, the settings that ran (``meta["settings"]``, :meth:`EditSettings.as_dict`) and the parts
    the edit was free to change (``meta["affect_parts"]``, comma-separated :data:`core.skeleton.EDIT_PARTS`
    names, e.g. ``"right_arm"``; ``meta["affect"]``: the whole :meth:`core.affect.Affect.as_dict`, how Auto
    decided included).
    Errors: :class:`InstructionError`, :class:`ClipTooShortError`, :class:`FrameRangeError`,
    :class:`SettingsError`, :class:`WeightsUnavailableError`, :class:`ModelOutputError` (all
    :class:`EditError`)."""
    return get_editor(weights).edit(clip, instruction, settings, progress=progress, cancel=cancel)


def edit_variations(clip: Clip, instruction: str, settings: EditSettings | None, count: int, *,
                    weights=None, progress: ProgressFn | None = None, cancel=None) -> list[Clip]:
    """``count`` candidate edits of ``clip`` (1 .. :data:`~core.settings.MAX_VARIATIONS`), sampled in one batched
    run: every denoising step is one network call for all candidates (window by window, each candidate
    auto-regressive on its own windows); the reconstruction (detail, contacts, rotation fit) runs per candidate.

    Candidate ``i`` (0-based) uses seed ``settings.seed + i`` and equals :func:`edit` with
    ``settings.variation(i)`` (to float rounding of the batched network call), so any variation can be made
    again alone; its ``meta["settings"]`` holds that seed, ``meta["variation"]`` is ``i + 1`` and
    ``meta["variations"]`` is ``count``. ``progress`` runs over the whole batch; ``cancel`` as :func:`edit`.
    Errors as :func:`edit`, plus :class:`SettingsError` for a ``count`` outside 1..8."""
    return get_editor(weights).edit_variations(clip, instruction, settings, count, progress=progress, cancel=cancel)
