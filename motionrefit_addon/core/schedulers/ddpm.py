"""Ancestral DDPM (Ho et al. 2020) over every training step: the reference implementation's rule."""
from __future__ import annotations

import math

import numpy as np

from .base import Scheduler


class DDPMScheduler(Scheduler):
    """All ``T`` steps from ``T - 1`` down to ``0``; each step samples the posterior
    ``q(x_{t-1} | x_t, x0) = N(mean, std^2)`` with ``mean = c0[t] x0 + ct[t] x_t`` (:meth:`posterior_mean`,
    :meth:`posterior_std`); after ``t = 0`` it returns ``x0``.

    :meth:`posterior_mean` and :meth:`posterior_std` use Python float coefficients, so they work on numpy
    arrays and torch tensors alike (the benchmark's torch reference loop uses them and adds its coordinator
    guidance to the mean before sampling)."""

    kind = "ddpm"
    stochastic = True

    def __init__(self, schedule=None):
        super().__init__(schedule)
        ab = np.asarray(self.schedule.alpha_bar, dtype=np.float64)
        ab_prev = np.concatenate([[1.0], ab[:-1]])
        beta = 1.0 - ab / ab_prev
        self.posterior_variance = beta * (1.0 - ab_prev) / (1.0 - ab)
        self.coef_x0 = beta * np.sqrt(ab_prev) / (1.0 - ab)
        self.coef_xt = (1.0 - ab_prev) * np.sqrt(1.0 - beta) / (1.0 - ab)

    def set_timesteps(self, steps: int | None = None) -> np.ndarray:
        n = self.schedule.num_steps
        if steps is not None and steps != n:
            raise ValueError(f"DDPM visits every one of the schedule's {n} steps, got steps={steps}")
        self.timesteps = np.arange(n - 1, -1, -1, dtype=np.int64)
        return self.timesteps

    def previous_timestep(self, t: int) -> int:
        return int(t) - 1

    def posterior_mean(self, x0, t: int, x_t):
        return float(self.coef_x0[t]) * x0 + float(self.coef_xt[t]) * x_t

    def posterior_std(self, t: int) -> float:
        return math.sqrt(float(self.posterior_variance[t]))

    def step(self, x0, t, x_t, rng=None):
        if int(t) == 0:
            return np.array(x0, dtype=np.float64)
        if rng is None:
            raise ValueError("DDPM steps draw noise: pass rng")
        mean = self.posterior_mean(x0, int(t), x_t)
        return mean + self.posterior_std(int(t)) * rng.standard_normal(np.shape(x_t))
