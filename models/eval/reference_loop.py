"""The reference implementation's sampling loop, re-created in torch eager for the speed benchmark.

What the public MotionReFit code does per 16-frame window (method notes §3-§5), with *our* networks,
noise schedule and windowing so that the benchmark's speed-up is a measured ratio on the same clip
with the same weights:

* ancestral **DDPM over all** ``T`` (100) steps, starting from ``N(0, I)``: the step rule is the core's
  :class:`~motionrefit_addon.core.schedulers.DDPMScheduler` (posterior mean and standard deviation), the
  x0-from-eps conversion the core's :func:`~motionrefit_addon.core.diffusion.x0_from_eps_with`, the very
  definitions training uses;
* **unbatched** classifier-free guidance: a conditional and an unconditional forward call per step
  (batch 1 each), ``pred = cond + guidance * (cond - uncond)``;
* x0 estimate clamped to ``[-1, 1]``, the 2 context frames re-written clean after every step;
* coordinator guidance on the posterior mean in the last ``coordinator_steps`` steps except ``t = 0``:
  ``mu <- mu + sigma_t * strength * d score / d mu`` (our coordinator's score is the *natural*
  probability, hence ``+``; the reference's discriminator scores "synthetic" and subtracts), one
  batch-1 ``backward()`` per guided step, as the reference does.

Torch is imported here; the add-on never imports this module (the benchmark imports it lazily for
its "reference loop" row only).
"""
from __future__ import annotations

import time

import numpy as np

from motionrefit_addon.core.canonical import window_frame
from motionrefit_addon.core.diffusion import NoiseSchedule, x0_from_eps_with
from motionrefit_addon.core.normalize import Normalizer
from motionrefit_addon.core.schedulers import DDPMScheduler
from motionrefit_addon.core.windows import CONTEXT, STRIDE, WINDOW, pad_to_windows, progress_indicators, window_starts

REFERENCE_STEPS = 100
REFERENCE_GUIDANCE = 2.0           # the reference's eps_u + 3 (eps_c - eps_u)
REFERENCE_COORDINATOR_STEPS = 5    # cg_diffusion_steps (t = 4..1 guided)
REFERENCE_COORDINATOR_STRENGTH = 1.0  # cg_alpha


def reference_edit(original: np.ndarray, text_embedding: np.ndarray, denoiser, coordinator, normalizer: Normalizer,
                   schedule: NoiseSchedule | None = None, *, prediction: str = "x0", seed: int = 0,
                   guidance: float = REFERENCE_GUIDANCE, coordinator_strength: float = REFERENCE_COORDINATOR_STRENGTH,
                   coordinator_steps: int = REFERENCE_COORDINATOR_STEPS) -> tuple[np.ndarray, dict]:
    """Edit ``original (F, 28, 3)`` world keypoints (metres, Y-up, model rate) the reference way.

    ``denoiser`` / ``coordinator``: the torch modules (:class:`models.networks.Denoiser` /
    ``Coordinator``; ``coordinator=None`` or strength 0 skips guidance). Returns ``(edited (F,28,3),
    stats)`` with ``stats`` = ``{"denoiser_calls", "coordinator_calls", "windows", "seconds"}``."""
    import torch

    scheduler = DDPMScheduler(schedule or NoiseSchedule())
    timesteps = scheduler.set_timesteps()

    denoiser.eval()
    if coordinator is not None:
        coordinator.eval()
    gen = torch.Generator().manual_seed(seed)
    original = np.asarray(original, dtype=np.float64)
    n = original.shape[0]
    padded = pad_to_windows(original)
    out = padded.copy()
    starts = window_starts(n)
    pis = progress_indicators(len(starts))
    text_c = torch.as_tensor(np.asarray(text_embedding, np.float32).reshape(1, -1))
    text_u = torch.zeros_like(text_c)
    calls = {"denoiser_calls": 0, "coordinator_calls": 0}
    t0 = time.perf_counter()
    for pi, s in zip(pis, starts):
        win = padded[s:s + WINDOW]
        orig = torch.as_tensor(normalizer.encode(window_frame(win).to_canonical(win)))[None]      # (1,16,84)
        frame = window_frame(out[s:s + CONTEXT])
        ctx = torch.as_tensor(normalizer.encode(frame.to_canonical(out[s:s + CONTEXT])))           # (2,84)
        prog = torch.full((1,), float(pi))
        x = torch.randn((1, WINDOW, ctx.shape[-1]), generator=gen)
        x0 = x
        for t in (int(v) for v in timesteps):
            x[:, :CONTEXT] = ctx
            tt = torch.full((1,), float(t))
            with torch.no_grad():
                cond = denoiser(x, orig, tt, text_c, prog)          # two separate, unbatched calls
                uncond = denoiser(x, orig, tt, text_u, prog)
            calls["denoiser_calls"] += 2
            pred = (cond + guidance * (cond - uncond)).double()
            xd = x.double()
            x0 = pred if prediction == "x0" else x0_from_eps_with(xd, pred, *scheduler.schedule.sqrt_coefficients(t))
            x0 = x0.clamp(-1.0, 1.0)
            x0[:, :CONTEXT] = ctx
            mu = scheduler.posterior_mean(x0, t, xd)
            if t == 0:
                x = x0.float()
                break
            sigma = scheduler.posterior_std(t)
            if coordinator is not None and coordinator_strength != 0.0 and t < coordinator_steps:
                m = mu.float().detach().requires_grad_(True)
                score = torch.sigmoid(coordinator(m, torch.zeros(1)))
                score.sum().backward()                               # batch 1, as the reference
                calls["coordinator_calls"] += 1
                g = m.grad.double()
                g[:, :CONTEXT] = 0.0
                mu = mu + sigma * coordinator_strength * g
            x = (mu + sigma * torch.randn(mu.shape, generator=gen, dtype=torch.float64)).float()
        x0 = x.double().clone()
        x0[:, :CONTEXT] = ctx
        world = frame.to_world(normalizer.decode(x0[0].float().numpy()))
        out[s + CONTEXT:s + WINDOW] = world[CONTEXT:]
    stats = dict(calls, windows=len(starts), seconds=time.perf_counter() - t0)
    return out[:n], stats


def load_torch_networks(source):
    """``(denoiser, coordinator or None, normalizer, schedule, prediction)`` as torch modules, from either

    * a weights folder (``manifest.json`` + ONNX, e.g. the shipped ``motionrefit_addon/weights``): the ONNX
      networks evaluated in torch eager (:mod:`.onnx_torch`, checked against onnxruntime), so the reference
      row runs the very weights the add-on runs, on a fresh clone; or
    * a ``models.train`` ``last.pt``: the torch networks the ONNX export was made from (``denoiser`` holds the
      exported, EMA, weights)."""
    from pathlib import Path

    if Path(source).is_dir():
        from motionrefit_addon.core.weights import load_manifest

        from .onnx_torch import coordinator_from_onnx, denoiser_from_onnx

        manifest = load_manifest(source, required=("denoiser",))
        diffusion = dict(manifest.constants["diffusion"])
        prediction = str(diffusion.pop("prediction", "x0"))
        coordinator = (coordinator_from_onnx(manifest.path("coordinator"), gradient=manifest.coordinator_gradient)
                       if manifest.has("coordinator") else None)
        return (denoiser_from_onnx(manifest.path("denoiser")), coordinator,
                Normalizer.from_dict(manifest.constants["normalizer"]), NoiseSchedule.from_dict(diffusion), prediction)
    from models.train import load_trained

    m = load_trained(source)
    return m.denoiser, m.coordinator, m.normalizer, m.schedule, m.prediction


def time_reference(checkpoint, original: np.ndarray, text_embedding: np.ndarray, *, threads: int = 1,
                   seed: int = 0, repeats: int = 1, coordinator_strength: float = REFERENCE_COORDINATOR_STRENGTH) -> dict:
    """The benchmark's "reference loop" row: edit ``original (F, 28, 3)`` (model rate, world metres) with the
    torch weights of ``checkpoint`` (a weights folder or a ``last.pt``, :func:`load_torch_networks`) the reference way, ``repeats`` times; returns ``{"seconds" (best of repeats),
    "seconds_all", "denoiser_calls", "coordinator_calls", "windows", "threads", "torch"}``.

    Imports torch; call it only from the benchmark's reference row."""
    import torch

    torch.set_num_threads(threads)
    den, coord, norm, schedule, prediction = load_torch_networks(checkpoint)
    times, stats = [], {}
    for _ in range(max(1, repeats)):
        _, stats = reference_edit(original, text_embedding, den, coord, norm, schedule, prediction=prediction,
                                  seed=seed, coordinator_strength=coordinator_strength if coord is not None else 0.0)
        times.append(stats["seconds"])
    return {**stats, "seconds": min(times), "seconds_all": times, "threads": threads, "torch": torch.__version__}


def reference_row(clip, text_embedding: np.ndarray, checkpoint=None, *, threads: int = 2, seed: int = 0,
                  repeats: int = 1) -> dict:
    """The benchmark's reference row for a :class:`~motionrefit_addon.core.clip.Clip` at any frame rate.

    The clip is resampled to the model rate and run through :func:`reference_edit` with the torch weights of
    ``checkpoint`` (default: the full model found under ``checkpoints/``, see
    :func:`models.eval.pipeline.find_checkpoints`). ``text_embedding (384,)`` is the instruction's shipped
    MiniLM embedding (the bench's own). Returns :func:`time_reference`'s dict plus ``"checkpoint"``; the
    time covers the sampler loop only (the add-on row to compare with is the bench's ``sampler_s``)."""
    from pathlib import Path

    from motionrefit_addon.core.axes import MODEL_FPS
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.core.resample import resample_clip

    if checkpoint is None:
        from .pipeline import REPO, find_checkpoints

        found = find_checkpoints(REPO / "checkpoints")
        if "full" not in found:
            raise FileNotFoundError("no trained checkpoint under checkpoints/*/last.pt for the reference row: "
                                    "pass checkpoint= (the last.pt the shipped ONNX weights were exported from)")
        checkpoint = found["full"]
    kp = keypoints(resample_clip(clip, MODEL_FPS))
    out = time_reference(checkpoint, kp, text_embedding, threads=threads, seed=seed, repeats=repeats)
    return {**out, "checkpoint": str(Path(checkpoint))}
