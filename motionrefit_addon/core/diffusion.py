"""The diffusion noise schedule (numpy): the one definition shared by training, export and the add-on.

Conventions
-----------
* ``T`` discrete steps indexed ``t = 0 .. T-1``; ``t = 0`` is the least noisy, ``t = T-1`` the noisiest.
  The networks receive ``t`` as a float32 number (the index itself, not ``t / T``).
* ``alpha_bar[t]`` is the cumulative signal fraction: ``x_t = sqrt(alpha_bar[t]) x_0 + sqrt(1 - alpha_bar[t]) eps``.
* Schedule: **cosine** (Nichol & Dhariwal 2021) with ``T = 100``. The reference's linear
  ``beta = 1e-4 .. 0.02`` over 100 steps stops at ``alpha_bar_T = 0.36`` (the last training input still
  holds 60 % signal, yet sampling starts from pure noise); the cosine schedule with its last beta clipped
  to 0.999 ends at ``alpha_bar_T ~ 2e-7``, i.e. pure noise, so training and sampling start from the same place.
* Prediction target: ``"x0"`` (the clean window) or ``"eps"`` (the noise); the shipped model's choice is
  stored in its config and the manifest, and :data:`DEFAULT_PREDICTION` is what training uses by default.
* Sampling: the step rules (deterministic DDIM over a subset of the ``T`` steps, ancestral DDPM over all of
  them) are the schedulers of :mod:`core.schedulers`; this module only defines the noise levels and the
  conversions between ``x_t``, ``x0`` and ``eps`` that training, the schedulers and the reference loop share
  (:func:`q_sample_from` / :func:`x0_from_eps_with` take the two square roots, so torch code uses them too).

All arrays are float64 internally; callers may pass float32 features ``(..., 16, 84)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

NUM_STEPS = 100           #: training diffusion steps T
DEFAULT_PREDICTION = "x0"
PREDICTIONS = ("x0", "eps")


def cosine_alpha_bar(num_steps: int, offset: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """``alpha_bar[t]`` for ``t = 0..num_steps-1`` of the cosine schedule (float64, decreasing to ~0)."""
    def f(u):
        return math.cos((u + offset) / (1.0 + offset) * math.pi / 2.0) ** 2

    betas = np.array([min(1.0 - f((i + 1) / num_steps) / f(i / num_steps), max_beta)
                      for i in range(num_steps)], dtype=np.float64)
    return np.cumprod(1.0 - betas)


def linear_alpha_bar(num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> np.ndarray:
    """The reference code's linear schedule (kept for comparison only: ``alpha_bar_T = 0.36`` at T=100)."""
    return np.cumprod(1.0 - np.linspace(beta_start, beta_end, num_steps, dtype=np.float64))


def q_sample_from(x0, noise, sqrt_ab, sqrt_one_minus_ab):
    """Forward process ``x_t = sqrt(ab) x0 + sqrt(1 - ab) noise`` for any array type (numpy or torch)."""
    return sqrt_ab * x0 + sqrt_one_minus_ab * noise


def x0_from_eps_with(x_t, eps, sqrt_ab, sqrt_one_minus_ab):
    """The clean estimate ``x0 = (x_t - sqrt(1 - ab) eps) / sqrt(ab)`` for any array type (numpy or torch)."""
    return (x_t - sqrt_one_minus_ab * eps) / sqrt_ab


@dataclass(frozen=True)
class NoiseSchedule:
    """A discrete noise schedule plus the conversions between x_t, x0 and eps.

    ``kind`` is ``"cosine"`` (the default and the one that reaches pure noise) or ``"linear"``
    (the reference's, for comparison)."""

    num_steps: int = NUM_STEPS
    kind: str = "cosine"
    alpha_bar: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if isinstance(self.num_steps, bool) or not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise ValueError(f"the noise schedule's num_steps must be a whole number of at least 1, "
                             f"got {self.num_steps!r}")
        if self.kind == "cosine":
            ab = cosine_alpha_bar(self.num_steps)
        elif self.kind == "linear":
            ab = linear_alpha_bar(self.num_steps)
        else:
            raise ValueError(f"unknown noise schedule kind {self.kind!r}: use 'cosine' or 'linear'")
        ab.setflags(write=False)
        object.__setattr__(self, "alpha_bar", ab)

    # -- (de)serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"num_steps": int(self.num_steps), "kind": self.kind}

    @classmethod
    def from_dict(cls, d: dict | None) -> "NoiseSchedule":
        d = d or {}
        n = d.get("num_steps", NUM_STEPS)
        return cls(num_steps=int(n) if isinstance(n, float) and n.is_integer() else n, kind=str(d.get("kind", "cosine")))

    # -- helpers ------------------------------------------------------------------------------
    def _ab(self, t, ndim: int) -> np.ndarray:
        """``alpha_bar`` at integer steps ``t`` (scalar or ``(B,)``), ``t = -1`` meaning 1, shaped to broadcast."""
        t = np.asarray(t)
        ab = np.where(t < 0, 1.0, self.alpha_bar[np.clip(t, 0, self.num_steps - 1)])
        return ab.reshape(ab.shape + (1,) * (ndim - ab.ndim)) if ab.ndim else ab

    def q_sample(self, x0: np.ndarray, t, noise: np.ndarray) -> np.ndarray:
        """Forward process: ``x_t = sqrt(ab) x0 + sqrt(1-ab) noise``; ``t`` scalar or ``(B,)`` over x0's first axis."""
        ab = self._ab(t, np.ndim(x0))
        return q_sample_from(x0, noise, np.sqrt(ab), np.sqrt(1.0 - ab))

    def x0_from_eps(self, x_t: np.ndarray, t, eps: np.ndarray) -> np.ndarray:
        ab = self._ab(t, np.ndim(x_t))
        return x0_from_eps_with(x_t, eps, np.sqrt(ab), np.sqrt(1.0 - ab))

    def sqrt_coefficients(self, t: int) -> tuple[float, float]:
        """``(sqrt(ab[t]), sqrt(1 - ab[t]))`` as Python floats for one integer step (``-1``: ``(1, 0)``)."""
        ab = 1.0 if t < 0 else float(self.alpha_bar[t])
        return math.sqrt(ab), math.sqrt(1.0 - ab)

    def eps_from_x0(self, x_t: np.ndarray, t, x0: np.ndarray) -> np.ndarray:
        ab = self._ab(t, np.ndim(x_t))
        return (x_t - np.sqrt(ab) * x0) / np.sqrt(np.maximum(1.0 - ab, 1e-12))

    def x0_from_prediction(self, x_t: np.ndarray, t, prediction: np.ndarray, target: str) -> np.ndarray:
        """The x0 estimate from a network output of kind ``target`` (``"x0"`` or ``"eps"``), unclamped."""
        if target == "x0":
            return np.asarray(prediction, dtype=np.float64)
        if target == "eps":
            return self.x0_from_eps(x_t, t, prediction)
        raise ValueError(f"unknown prediction target {target!r}: use one of {PREDICTIONS}")
