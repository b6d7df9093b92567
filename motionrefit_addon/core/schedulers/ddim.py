"""Deterministic DDIM (``eta = 0``, Song et al. 2021) over a subset of the training steps."""
from __future__ import annotations

import numpy as np

from .base import Scheduler


class DDIMScheduler(Scheduler):
    """``steps`` evenly spaced steps from ``T - 1`` down to ``0``; each step re-noises the clean estimate to
    the next visited level along the predicted noise: ``x' = sqrt(ab') x0 + sqrt(1 - ab') eps(x_t, x0)``
    (the last step goes to "t = -1", ``ab = 1``, i.e. returns ``x0``)."""

    kind = "ddim"

    def set_timesteps(self, steps: int) -> np.ndarray:
        n = self.schedule.num_steps
        if not 1 <= steps <= n:
            raise ValueError(f"sampling steps must be in 1..{n}, got {steps}")
        self.timesteps = np.round(np.linspace(n - 1, 0, steps)).astype(np.int64)
        self._prev = {int(t): (int(self.timesteps[i + 1]) if i + 1 < steps else -1)
                      for i, t in enumerate(self.timesteps)}
        return self.timesteps

    def previous_timestep(self, t: int) -> int:
        return self._prev[int(t)]

    def step(self, x0, t, x_t, rng=None):
        eps = self.schedule.eps_from_x0(x_t, t, x0)
        ab_prev = self.schedule._ab(self.previous_timestep(t), 0)
        return np.sqrt(ab_prev) * x0 + np.sqrt(1.0 - ab_prev) * eps
