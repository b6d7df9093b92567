"""The scheduler interface (see :mod:`core.schedulers`)."""
from __future__ import annotations

import numpy as np

from ..diffusion import NoiseSchedule


class Scheduler:
    """Base of the schedulers: ``set_timesteps(steps)`` then ``step(x0, t, x_t, rng)`` per visited step.

    ``timesteps``: the integer diffusion steps the sampler visits, descending from ``T - 1`` to ``0``.
    ``schedule``: the :class:`~core.diffusion.NoiseSchedule` (noise levels and conversions)."""

    kind = ""
    #: whether :meth:`step` draws noise from ``rng``
    stochastic = False

    def __init__(self, schedule: NoiseSchedule | None = None):
        self.schedule = schedule or NoiseSchedule()
        self.timesteps = np.zeros(0, dtype=np.int64)

    def set_timesteps(self, steps: int) -> np.ndarray:
        """Choose the ``steps`` diffusion steps to visit; returns (and stores) :attr:`timesteps`."""
        raise NotImplementedError

    def step(self, x0: np.ndarray, t: int, x_t: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """``x`` at the step after ``t`` (the clean ``x0`` itself after ``t = 0``), from ``x_t`` and the
        loop's clean estimate ``x0`` (float64 arrays of the same shape)."""
        raise NotImplementedError

    def previous_timestep(self, t: int) -> int:
        """The step visited after ``t`` (``-1`` after the last one)."""
        ts = [int(v) for v in self.timesteps]
        i = ts.index(int(t))
        return ts[i + 1] if i + 1 < len(ts) else -1

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.schedule!r}, steps={len(self.timesteps)})"
