"""Body-part coordinator guidance, model v2's rule (numpy; the coordinator is injected as a function).

The first rule (``x0 += strength * d sigmoid(D(x0, 0)) / dx0`` in the last steps, see :mod:`.sampler`) made every
measure worse at any strength (``docs/results.md``; ``model-review-2026-12.md`` §5): the sigmoid's gradient
vanishes where the coordinator is confident (p = 0.007 on composites), it was asked about a clean window at
t = 0 though trained on noised ones, the step had no noise-level scale (40-100x the official code's), it moved
the pelvis (one feature unit is metres of root), its gradient was as rough as white noise, and the final step
fed the output directly. This rule follows the official code (``gaussian_diffusion.py``: the posterior mean
moves by ``sigma_t * grad D(mu_t, t)`` at the true step, not on the last one):

* after the DDIM update to ``t_prev`` the coordinator is asked about the noised window itself,
  ``D(x_{t_prev}, t_prev)`` (the levels it was trained at, ``t_prev <= t_max``), and never at ``t_prev = -1``
  (the output: nothing would follow the nudge);
* the gradient is of the **logit** (not saturated), with the context frames and the pelvis channels zeroed,
  smoothed over time (a Gaussian over frames) so it moves limbs along their path rather than jittering them;
* the step is ``strength * sqrt(1 - alpha_bar[t_prev]) * g``: it fades as the noise does, so strength 1 is
  about the official scale.

The sampler (:mod:`.sampler`) runs this rule for weights whose manifest says ``constants.coordinator_gradient:
"logit"`` (their coordinator graph returns the logit's gradient) and the first rule for weights that do not.
Measured on the shipped model it does not help either (``models/MODEL_CARD.md``, "Coordinator guidance"), so the
default strength stays 0.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .diffusion import NoiseSchedule

#: the leading feature channels that are the root (pelvis keypoint x, y, z): classifier-free guidance weighs them
#: with ``root_guidance`` (:func:`.sampler.guidance_weights`) and coordinator guidance never moves them
ROOT_CHANNELS = 3
#: standard deviation (model frames) of the temporal smoothing of the gradient
SMOOTH_FRAMES = 1.5

LogitGradFn = Callable[[np.ndarray, np.ndarray], tuple]


def smooth_over_time(g: np.ndarray, sigma: float = SMOOTH_FRAMES) -> np.ndarray:
    """``(..., F, C)`` smoothed along the frame axis (``-2``) with a normalised Gaussian of ``sigma`` frames
    (edges renormalised, so a constant stays constant)."""
    g = np.asarray(g, dtype=np.float64)
    if sigma <= 0:
        return g.copy()
    radius = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    n = g.shape[-2]
    out = np.zeros_like(g)
    weight = np.zeros(n)
    for offset, w in zip(range(-radius, radius + 1), k):
        lo, hi = max(0, -offset), min(n, n - offset)
        if lo >= hi:
            continue
        out[..., lo:hi, :] += w * g[..., lo + offset:hi + offset, :]
        weight[lo:hi] += w
    return out / weight[:, None]


def coordinator_nudge(x_prev: np.ndarray, t_prev: int, logit_grad_fn: LogitGradFn, schedule: NoiseSchedule,
                      strength: float, *, context: int, t_max: int | None,
                      root_channels: int = ROOT_CHANNELS, sigma: float = SMOOTH_FRAMES) -> tuple[np.ndarray, bool]:
    """One guidance step on the window ``x_prev (16, 84)`` (or the windows ``(N, 16, 84)`` of ``N`` candidates,
    in one call) just updated to step ``t_prev``.

    ``logit_grad_fn(x (N,16,84), t (N,)) -> (score (N,), grad (N,16,84))`` with ``grad`` the gradient of the
    coordinator's *logit*. Returns ``(x_prev', guided)``; unguided (unchanged copy) when ``strength`` is 0,
    ``t_prev < 0`` (the output) or above ``t_max``."""
    x = np.array(x_prev, dtype=np.float64)
    if strength == 0.0 or t_prev < 0 or (t_max is not None and t_prev > t_max):
        return x, False
    batch = x.reshape((-1,) + x.shape[-2:])
    _, grad = logit_grad_fn(batch.astype(np.float32), np.full(batch.shape[0], float(t_prev), np.float32))
    g = np.asarray(grad, dtype=np.float64).reshape(batch.shape)
    g[:, :context] = 0.0
    g[:, :, :root_channels] = 0.0
    g = smooth_over_time(g, sigma)
    g[:, :context] = 0.0
    scale = np.sqrt(1.0 - schedule.alpha_bar[int(t_prev)])
    return x + strength * scale * g.reshape(x.shape), True
