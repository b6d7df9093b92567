"""Schedulers: the step rule of the sampling loop, one small class per kind (in the manner of diffusers).

A scheduler owns the order of the diffusion steps the sampler visits and how it moves from ``x_t`` to the
next, noisier-to-cleaner ``x``, given the loop's final clean estimate ``x0`` of that step::

    scheduler = make_scheduler("ddim", NoiseSchedule())
    scheduler.set_timesteps(25)
    for t in scheduler.timesteps:
        x0 = ...                                   # network, guidance, clamping, coordinator
        x = scheduler.step(x0, t, x, rng)

``ddim`` (:class:`DDIMScheduler`, deterministic, any number of steps) is what the add-on runs; ``ddpm``
(:class:`DDPMScheduler`, ancestral, every training step) is the reference implementation's rule and the
benchmark's reference loop. A weights manifest names its kind (``sampler_defaults.sampler``, default
``"ddim"``). Every scheduler is tested by the one common test in ``tests/core/test_schedulers.py``.
"""
from __future__ import annotations

from .base import Scheduler
from .ddim import DDIMScheduler
from .ddpm import DDPMScheduler

#: Scheduler kinds by the name a weights manifest uses.
SCHEDULERS: dict[str, type[Scheduler]] = {"ddim": DDIMScheduler, "ddpm": DDPMScheduler}
DEFAULT_SCHEDULER = "ddim"


def make_scheduler(kind: str, schedule) -> Scheduler:
    """The scheduler of ``kind`` (a key of :data:`SCHEDULERS`) over the noise ``schedule``."""
    try:
        cls = SCHEDULERS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown sampler kind {kind!r}: use one of {', '.join(SCHEDULERS)}") from None
    return cls(schedule)


__all__ = ["Scheduler", "DDIMScheduler", "DDPMScheduler", "SCHEDULERS", "DEFAULT_SCHEDULER", "make_scheduler"]
