"""The one editing sampler (numpy; the networks are injected as plain functions).

Used by the add-on (onnxruntime sessions wrapped as functions) and by torch evaluation
(torch modules wrapped the same way), so both run exactly the same loop.

Network functions (all arrays float32)
--------------------------------------
``denoise_fn(x_t (2N,16,84), original (2N,16,84), t (2N,), text (2N,384), progress (2N,)) -> (2N,16,84)``
    For ``N`` candidates (1 for one edit, up to 8 variations: :func:`edit_keypoints_batch`), rows
    ``0..N-1`` are the conditional passes of candidates ``0..N-1``, rows ``N..2N-1`` their unconditional
    ones (text embedding zeroed); the batch axis leads every input and the output, and each row depends
    only on its own inputs (wrappers that alter rows, e.g. holding channels to ``original``, compose).
    The output is the network's raw prediction, of kind ``prediction`` (``"x0"`` or ``"eps"``).
``coordinator_grad_fn(x (N,16,84), t (N,)) -> (score (N,), grad (N,16,84))``
    ``score`` is the coordinator's "natural" probability ``sigmoid(logit)`` of each window ``x`` at diffusion
    step ``t``; ``grad`` is the gradient with respect to ``x`` of what ``coordinator_gradient`` names (the
    weights' ``constants.coordinator_gradient``, :data:`~.weights.COORDINATOR_GRADIENTS`), which also picks the
    guidance rule: ``"logit"`` model v2's rule (:func:`~.guidance.coordinator_nudge`), ``"probability"`` the
    first rule (weights that do not say).

Per window (16 frames at :data:`~.axes.MODEL_FPS`, 2 clean context frames, see :mod:`.windows`)
-------------------------------------------------------------------------------------------
1. the original window is canonicalised by its own first frame, the 2 context frames (the previous
   window's last two generated frames; the original's first two for window 0) by the first context frame;
   both are normalised to features;
2. from ``N(0, I)`` over the scheduler's ``steps`` steps (:mod:`.schedulers`; DDIM in the add-on); each step:
   write the clean context into ``x_t``, one batch-2N call (cond + uncond of every candidate), classifier-free guidance
   ``pred = cond + w * (cond - uncond)`` per channel, ``w = guidance`` (so guidance 0 is the plain
   conditional model; the reference's ``eps_u + 3 (eps_c - eps_u)`` is guidance 2) except on the 3 root
   (pelvis) channels, where ``w = root_guidance`` when it is set, x0 estimate
   clamped to ``[-1, 1]``; context written back; the scheduler's update (:meth:`.schedulers.Scheduler.step`).
   Coordinator guidance (``coordinator_strength`` > 0) in the final ``coordinator_steps`` steps, only where the
   step guided is ``<= coordinator_t_max`` (the noise levels the coordinator was trained at, ``coordinator.t_max``
   of the training config; ``None``: every step), one rule per ``coordinator_gradient``:

   * ``"logit"`` (model v2): after the update to ``t_prev``, ``x_{t_prev} += strength * sqrt(1 - alpha_bar)
     * smooth(d logit D(x_{t_prev}, t_prev) / dx)`` with the context frames and pelvis channels left alone,
     never after the last step (``t_prev = -1``: nothing would follow), see :mod:`.guidance`;
   * ``"probability"`` (the first rule): before the update, ``x0 += strength * d sigmoid(D(x0, 0)) / dx0``
     (clamped again), the step ``t`` gated;
3. decode, map back to world with the context's frame, keep the 14 new frames.

Every setting (seed, steps, guidance, root guidance, coordinator) comes in one
:class:`~.settings.EditSettings`. Candidate ``i`` of a batch draws its noise from its own generator seeded
``seed + i``, in the same order as a single edit, so it equals the single edit with that seed.

Temporal edits: with ``edit_frames`` only the windows whose new frames touch the mask are sampled
(progress indicators spread over those windows); every frame outside the mask is the original, exactly;
inside the mask the edit is cross-faded in and out with a cosine ramp whose length is chosen so that the
blend is no faster than the faster of the original and the edit (see :func:`blend_edit`).
"""
from __future__ import annotations

import copy
from typing import Callable, Sequence

import numpy as np

from .canonical import window_frame
from .diffusion import DEFAULT_PREDICTION
from .errors import Cancelled, cancel_check, raise_if_cancelled
from .guidance import ROOT_CHANNELS, coordinator_nudge
from .normalize import FEATURES, Normalizer
from .schedulers import DDIMScheduler, Scheduler
from .settings import EditSettings, check_variations
from .skeleton import NUM_KEYPOINTS
from .weights import COORDINATOR_GRADIENTS, LEGACY_COORDINATOR_GRADIENT
from .windows import CONTEXT, STRIDE, WINDOW, pad_to_windows, progress_indicators, window_starts

TEXT_DIM = 384
MIN_RAMP, MAX_RAMP = 2, 8   #: cross-fade lengths (model frames) tried at the ends of a temporal edit

DenoiseFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
CoordinatorGradFn = Callable[[np.ndarray, np.ndarray], tuple]


__all__ = ["Cancelled", "edit_keypoints", "edit_keypoints_batch", "sample_windows", "blend_edit", "edited_windows",
           "guidance_weights"]


def guidance_weights(settings: EditSettings):
    """The classifier-free guidance weight ``w``: the scalar ``guidance``, or, when ``root_guidance`` differs
    from it, ``(84,)`` float64 weights with ``root_guidance`` on the :data:`ROOT_CHANNELS` root channels."""
    if settings.root_guidance is None or settings.root_guidance == settings.guidance:
        return settings.guidance
    w = np.full(FEATURES, settings.guidance, dtype=np.float64)
    w[:ROOT_CHANNELS] = settings.root_guidance
    return w


def edited_windows(num_frames: int, edit_frames: np.ndarray | None) -> list[int]:
    """Indices of the windows to sample: those whose new frames (all 16 for window 0, else the last 14)
    contain a frame of the ``edit_frames`` mask ``(num_frames,)``; all windows when the mask is ``None``."""
    starts = window_starts(num_frames)
    if edit_frames is None:
        return list(range(len(starts)))
    mask = np.asarray(edit_frames, dtype=bool)
    if mask.shape != (num_frames,):
        raise ValueError(f"edit_frames must be a bool mask of shape ({num_frames},), got {mask.shape}")
    picked = []
    for k, s in enumerate(starts):
        lo = 0 if k == 0 else s + CONTEXT
        if mask[lo:s + WINDOW].any():
            picked.append(k)
    return picked


def _max_speed(kp: np.ndarray) -> np.ndarray:
    """Per-frame-pair speed ``(F-1,)``: the largest keypoint displacement (metres per model frame)."""
    if kp.shape[0] < 2:
        return np.zeros(0)
    return np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(axis=-1)


def _ramp(length: int) -> np.ndarray:
    """Cosine weights rising strictly between 0 and 1 over ``length`` frames."""
    i = np.arange(1, length + 1)
    return 0.5 - 0.5 * np.cos(np.pi * i / (length + 1))


def blend_edit(original: np.ndarray, generated: np.ndarray, edit_frames: np.ndarray,
               min_ramp: int = MIN_RAMP, max_ramp: int = MAX_RAMP) -> np.ndarray:
    """Merge a temporal edit: ``original`` and ``generated`` are ``(F, 28, 3)`` world keypoints.

    Frames outside the ``edit_frames`` mask are ``original`` exactly. Each run of masked frames is
    ``generated``, cross-faded from/to the original with a cosine ramp *inside* the run at each end that
    touches unedited frames. The ramp length is the shortest in ``min_ramp..max_ramp`` (capped at half the
    run) for which the blended speed near that end does not exceed ``max(original's largest speed,
    generated run's largest speed)``; the longest allowed ramp is used when none does."""
    original = np.asarray(original, dtype=np.float64)
    generated = np.asarray(generated, dtype=np.float64)
    mask = np.asarray(edit_frames, dtype=bool)
    n = original.shape[0]
    weight = mask.astype(np.float64)
    limit_orig = _max_speed(original).max(initial=0.0)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):          # run of masked frames [a, b)
        run = b - a
        limit = max(limit_orig, _max_speed(generated[a:b]).max(initial=0.0))
        longest = max(1, min(max_ramp, run // 2 if (a > 0 and b < n) else run))
        for side in ("start", "end"):
            if (side == "start" and a == 0) or (side == "end" and b == n):
                continue
            chosen = longest
            for length in range(min(min_ramp, longest), longest + 1):
                w = _ramp(length) if side == "start" else _ramp(length)[::-1]
                lo, hi = (a, a + length) if side == "start" else (b - length, b)
                trial = weight.copy()
                trial[lo:hi] = np.minimum(trial[lo:hi], w)
                zone = slice(max(lo - 1, 0), min(hi + 1, n))
                blended = original[zone] + trial[zone, None, None] * (generated[zone] - original[zone])
                if _max_speed(blended).max(initial=0.0) <= limit + 1e-9:
                    chosen = length
                    break
            w = _ramp(chosen) if side == "start" else _ramp(chosen)[::-1]
            lo, hi = (a, a + chosen) if side == "start" else (b - chosen, b)
            weight[lo:hi] = np.minimum(weight[lo:hi], w)
    out = original + weight[:, None, None] * (generated - original)
    out[~mask] = original[~mask]
    return out


def sample_windows(original_window: np.ndarray, contexts: np.ndarray, text_embedding: np.ndarray,
                   progress_value: float, denoise_fn: DenoiseFn, coordinator_grad_fn: CoordinatorGradFn | None,
                   normalizer: Normalizer, scheduler: Scheduler, rngs: Sequence[np.random.Generator],
                   settings: EditSettings, *, prediction: str,
                   coordinator_gradient: str = LEGACY_COORDINATOR_GRADIENT,
                   before_step: Callable[[], None] | None = None,
                   after_step: Callable[[], None] | None = None) -> np.ndarray:
    """Generate one window for each of ``N = len(rngs)`` candidates as one batch. ``original_window (16,28,3)``
    (shared) and ``contexts (N,2,28,3)`` (each candidate's own clean context) are world keypoints (metres,
    Y-up); returns the generated windows ``(N,16,28,3)`` in world space (frames 0-1 = the context).

    Candidate ``j`` draws its noise from ``rngs[j]`` only, in the same order as a run with ``N = 1``, and each
    network row depends only on its own inputs, so candidate ``j`` equals the single run with ``rngs[j]`` (to
    the network's float rounding at another batch size). ``scheduler`` has had ``set_timesteps(settings.steps)``;
    ``coordinator_gradient`` picks the guidance rule (module docstring); ``before_step``/``after_step`` are
    called once per batched step."""
    n = len(rngs)
    contexts = np.asarray(contexts, dtype=np.float64)
    if n < 1 or contexts.shape != (n, CONTEXT, NUM_KEYPOINTS, 3):
        raise ValueError(f"contexts must be ({n}, {CONTEXT}, {NUM_KEYPOINTS}, 3) for {n} generators, got {contexts.shape}")
    orig_canon = window_frame(original_window).to_canonical(original_window)
    orig_feat = normalizer.encode(orig_canon).astype(np.float64)                          # (16, 84)
    frames = [window_frame(c) for c in contexts]
    ctx_feat = np.stack([normalizer.encode(f.to_canonical(c)).astype(np.float64)
                         for f, c in zip(frames, contexts)])                               # (N, 2, 84)

    text_row = np.asarray(text_embedding, np.float32).reshape(1, TEXT_DIM)
    text = np.concatenate([np.repeat(text_row, n, axis=0), np.zeros((n, TEXT_DIM), np.float32)])
    orig_in = np.repeat(orig_feat[None], 2 * n, axis=0).astype(np.float32)
    prog_in = np.full(2 * n, progress_value, np.float32)

    schedule = scheduler.schedule
    timesteps = scheduler.timesteps
    w = guidance_weights(settings)
    strength, t_max = settings.coordinator_strength, settings.coordinator_t_max
    guided = coordinator_grad_fn is not None and strength != 0.0
    first_guided = len(timesteps) - settings.coordinator_steps
    x = np.stack([rng.standard_normal((WINDOW, FEATURES)) for rng in rngs])            # (N, 16, 84)
    x0 = x
    for i, t in enumerate(timesteps):
        if before_step is not None:
            before_step()
        x[:, :CONTEXT] = ctx_feat
        x_in = np.concatenate([x, x]).astype(np.float32)
        out = np.asarray(denoise_fn(x_in, orig_in, np.full(2 * n, float(t), np.float32), text, prog_in),
                         dtype=np.float64)
        if out.shape != x_in.shape:
            raise ValueError(f"denoise_fn returned shape {out.shape} for inputs {x_in.shape}: it must keep the "
                             f"batch (rows 0..N-1 conditional, N..2N-1 unconditional)")
        cond, uncond = out[:n], out[n:]
        pred = cond + w * (cond - uncond)
        x0 = np.clip(schedule.x0_from_prediction(x, t, pred, prediction), -1.0, 1.0)
        if (guided and coordinator_gradient == "probability" and i >= first_guided
                and (t_max is None or t <= t_max)):
            x0[:, :CONTEXT] = ctx_feat
            _, grad = coordinator_grad_fn(x0.astype(np.float32), np.zeros(n, np.float32))
            grad = np.asarray(grad, dtype=np.float64).reshape(n, WINDOW, FEATURES)
            grad[:, :CONTEXT] = 0.0
            x0 = np.clip(x0 + strength * grad, -1.0, 1.0)
        x0[:, :CONTEXT] = ctx_feat
        x = np.stack([scheduler.step(x0[j], t, x[j], rngs[j]) for j in range(n)])
        if guided and coordinator_gradient == "logit" and i >= first_guided:
            x, _ = coordinator_nudge(x, scheduler.previous_timestep(t), coordinator_grad_fn, schedule, strength,
                                     context=CONTEXT, t_max=t_max)
        if after_step is not None:
            after_step()
    x0[:, :CONTEXT] = ctx_feat
    return np.stack([f.to_world(normalizer.decode(x0[j].astype(np.float32))) for j, f in enumerate(frames)])


def edit_keypoints(original: np.ndarray, text_embedding: np.ndarray, denoise_fn: DenoiseFn,
                   coordinator_grad_fn: CoordinatorGradFn | None, normalizer: Normalizer, settings: EditSettings, *,
                   edit_frames: np.ndarray | None = None, scheduler: Scheduler | None = None,
                   prediction: str = DEFAULT_PREDICTION, coordinator_gradient: str = LEGACY_COORDINATOR_GRADIENT,
                   progress: Callable[[int, int], None] | None = None, cancel=None) -> np.ndarray:
    """Edit a keypoint sequence with the text instruction embedded as ``text_embedding (384,)``.

    ``original``: ``(F, 28, 3)`` world keypoints (metres, Y-up) at the model rate, ``F >= 16``.
    ``settings``: seed, steps, guidance, root guidance and coordinator settings (its ``frames``,
    ``clean_feet`` and ``keep_root_path`` belong to the engine and are not read here).
    ``edit_frames``: optional bool mask ``(F,)`` of the frames to edit (``None``: all).
    ``scheduler``: the step rule (default: DDIM on the default noise schedule); the sampler works on a copy.
    ``coordinator_gradient``: what ``coordinator_grad_fn``'s gradient is of, and so the guidance rule (the
    weights' ``constants.coordinator_gradient``; the module docstring).
    ``progress(done_steps, total_steps)`` is called after every denoising step; ``cancel`` (a callable
    returning bool, or an object with ``is_set()``) is checked before every step and raises
    :class:`Cancelled`. Deterministic for ``settings.seed``. Returns the edited ``(F, 28, 3)`` world keypoints.
    """
    return edit_keypoints_batch(original, text_embedding, denoise_fn, coordinator_grad_fn, normalizer, settings, 1,
                                edit_frames=edit_frames, scheduler=scheduler, prediction=prediction,
                                coordinator_gradient=coordinator_gradient, progress=progress, cancel=cancel)[0]


def edit_keypoints_batch(original: np.ndarray, text_embedding: np.ndarray, denoise_fn: DenoiseFn,
                         coordinator_grad_fn: CoordinatorGradFn | None, normalizer: Normalizer,
                         settings: EditSettings, count: int, *, edit_frames: np.ndarray | None = None,
                         scheduler: Scheduler | None = None, prediction: str = DEFAULT_PREDICTION,
                         coordinator_gradient: str = LEGACY_COORDINATOR_GRADIENT,
                         progress: Callable[[int, int], None] | None = None, cancel=None) -> np.ndarray:
    """``count`` candidate edits of one sequence in one batch (variations); returns ``(count, F, 28, 3)``.

    Candidate ``i`` uses seed ``settings.seed + i`` (:meth:`EditSettings.variation`) and equals
    :func:`edit_keypoints` with that seed; every window runs all candidates through one batched network call
    per step (``2 * count`` denoiser rows), window after window, each candidate auto-regressive on its own
    previous window. Arguments as :func:`edit_keypoints`; ``progress(done, total)`` counts batched steps
    (``total`` = windows x steps, whatever ``count``). ``count``: 1 .. :data:`~.settings.MAX_VARIATIONS`."""
    count = check_variations(count)
    original = np.asarray(original, dtype=np.float64)
    if original.ndim != 3 or original.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"original must be (frames, {NUM_KEYPOINTS}, 3) keypoints, got {original.shape}")
    if not isinstance(settings, EditSettings):
        raise TypeError(f"settings must be an EditSettings, got {type(settings).__name__}")
    num_frames = original.shape[0]
    if settings.coordinator_strength != 0.0 and coordinator_grad_fn is None:
        raise ValueError("coordinator_strength is non-zero but no coordinator_grad_fn was given")
    if coordinator_gradient not in COORDINATOR_GRADIENTS:
        raise ValueError(f"coordinator_gradient must be one of {COORDINATOR_GRADIENTS}, got {coordinator_gradient!r}")
    scheduler = copy.copy(scheduler) if scheduler is not None else DDIMScheduler()
    scheduler.set_timesteps(settings.steps)
    is_cancelled = cancel_check(cancel)
    todo = edited_windows(num_frames, edit_frames)
    padded = pad_to_windows(original)
    generated = np.repeat(padded[None], count, axis=0)
    pis = progress_indicators(len(todo))
    rngs = [np.random.default_rng(settings.variation(i).seed) for i in range(count)]
    total = len(todo) * len(scheduler.timesteps)
    done = 0

    def after_step():
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    for pi, k in zip(pis, todo):
        s = k * STRIDE
        windows = sample_windows(padded[s:s + WINDOW], generated[:, s:s + CONTEXT], text_embedding, float(pi),
                                 denoise_fn, coordinator_grad_fn, normalizer, scheduler, rngs, settings,
                                 prediction=prediction, coordinator_gradient=coordinator_gradient,
                                 before_step=lambda: raise_if_cancelled(is_cancelled),
                                 after_step=after_step)
        generated[:, s + CONTEXT:s + WINDOW] = windows[:, CONTEXT:]

    generated = generated[:, :num_frames]
    if edit_frames is None:
        return generated
    mask = np.asarray(edit_frames, dtype=bool)
    return np.stack([blend_edit(original, g, mask) for g in generated])
