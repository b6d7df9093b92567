"""The two networks: the conditional denoiser and the body-part coordinator (discriminator).

Both are small pre-norm transformers over one 16-frame window of 84 keypoint features (28 keypoints x 3,
normalised to [-1, 1], see ``motionrefit_addon/core/normalize.py``). Attention is written out as
matmul + softmax (no fused scaled-dot-product attention) so that ``torch.onnx.export`` and ``make_fx``
(for the coordinator's gradient graph) can trace it.

Denoiser
    tokens = [condition ; 16 frame tokens] + learned positions (17 tokens)
    frame token  = (Linear(x_t) + Linear(original)) / 2  (+ a learned flag on the 2 clean context frames)
    condition    = MLP(sinusoid(t)) + Linear(text 384 -> d) + MLP(sinusoid(100 * progress))
    output       = Linear(d -> 84) of the 16 frame tokens (an x0 or eps prediction, see the diffusion config)
    adaptive norm (``adaptive_norm``, model v3): the condition also modulates every block, DiT-style (adaLN):
                   Linear(SiLU(condition)) gives each block a shift and scale for both LayerNorms and a gain
                   on both residual branches, so every frame token reads t, the instruction and the progress
                   in every layer rather than only through attention to the condition token. The modulation
                   is zero-initialised: a network grown from one without it computes exactly what it did.
    depth growth   a trained network can also grow deeper: new blocks are appended after the trained ones with
                   their residual outputs at zero (``Block.zero_residual``), so they start as the identity.
    part head    = (``part_head``, model v2) MLP(Linear(text)) -> one logit per edit part
                   (``motionrefit_addon.core.skeleton.EDIT_PARTS``): which parts the instruction changes.
                   It reads the denoiser's own text projection, so its loss also teaches that projection to
                   tell "left" from "right"; exported on its own (text -> probabilities) for the add-on's
                   automatic body-part lock.
Coordinator
    tokens = [MLP(sinusoid(t)) ; Linear(x) per frame] + learned positions
             (``velocity_features``: Linear([x, 10 * (x_f - x_{f-1})]) per frame)
    output = MLP(mean of the frame tokens) -> one logit per window, positive = "natural" motion
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from motionrefit_addon.core.skeleton import EDIT_PARTS
from motionrefit_addon.core.weights import COORDINATOR_GRADIENTS

WINDOW = 16          # frames per window (motionrefit_addon.core.windows.WINDOW)
CONTEXT = 2          # clean context frames at the start of a window
FEATURES = 84        # 28 keypoints x 3
TEXT_DIM = 384       # MiniLM sentence embedding
VELOCITY_SCALE = 10.0  # coordinator velocity features: per-frame feature deltas (std ~0.02) x 10 ~ positions' scale
NUM_PARTS = len(EDIT_PARTS)


def _from_dict(cls, d: dict | None):
    d = dict(d or {})
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}; known keys: {sorted(known)}")
    return cls(**d)


@dataclass
class DenoiserConfig:
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.0
    #: model v2: an auxiliary head predicting the edited parts from the text (False: the first models' layout)
    part_head: bool = False
    #: model v3: the condition modulates every block (adaLN, see the module docstring); False: v2's layout
    adaptive_norm: bool = False

    to_dict = asdict

    @classmethod
    def from_dict(cls, d: dict | None) -> "DenoiserConfig":
        return _from_dict(cls, d)


@dataclass
class CoordinatorConfig:
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.0
    #: also feed per-frame velocities (x[1:] - x[:-1], zero for frame 0, times VELOCITY_SCALE) next to
    #: the positions; False = the original input layer (checkpoints without the key load unchanged)
    velocity_features: bool = False

    to_dict = asdict

    @classmethod
    def from_dict(cls, d: dict | None) -> "CoordinatorConfig":
        return _from_dict(cls, d)


class SinusoidalEmbedding(nn.Module):
    """``(B,)`` float values -> ``(B, dim)`` [sin, cos] features (transformer positional-encoding frequencies)."""

    def __init__(self, dim: int, max_period: float = 10000.0):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(max_period) * torch.arange(half) / half), persistent=False)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        a = v.float()[:, None] * self.freqs[None, :]
        return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class ScalarEmbedding(nn.Module):
    """A scalar per sample (diffusion step, progress) -> ``(B, d)``: sinusoid then Linear-SiLU-Linear."""

    def __init__(self, d: int, scale: float = 1.0):
        super().__init__()
        self.scale = scale
        self.sin = SinusoidalEmbedding(d)
        self.mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.sin(v * self.scale))


class SelfAttention(nn.Module):
    """Multi-head self-attention as explicit matmul + softmax. ``(B, T, d) -> (B, T, d)``."""

    def __init__(self, d: int, n_heads: int, dropout: float):
        super().__init__()
        if d % n_heads:
            raise ValueError(f"d_model {d} is not divisible by n_heads {n_heads}")
        self.n_heads = n_heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        h = self.n_heads
        q, k, v = self.qkv(x).split(d, dim=2)
        q = q.reshape(b, n, h, d // h).transpose(1, 2)          # (B, H, T, hd)
        k = k.reshape(b, n, h, d // h).transpose(1, 2)
        v = v.reshape(b, n, h, d // h).transpose(1, 2)
        att = torch.matmul(q, k.transpose(-2, -1)) * (1.0 / math.sqrt(d // h))
        att = self.drop(torch.softmax(att, dim=-1))
        y = torch.matmul(att, v).transpose(1, 2).reshape(b, n, d)
        return self.drop(self.proj(y))


class Block(nn.Module):
    """Pre-norm transformer block: x + Attn(LN(x)); x + MLP(LN(x)).

    ``adaptive``: a condition vector ``c (B, d)`` modulates it (adaLN): ``x + (1 + g1) * Attn(LN(x) * (1 + s1)
    + b1)``, the same for the MLP with ``(b2, s2, g2)``, all six from ``mod = Linear(SiLU(c))``. ``mod`` starts
    at zero (:meth:`zero_modulation`), where the block is the plain one."""

    def __init__(self, d: int, n_heads: int, ff_mult: int, dropout: float, adaptive: bool = False):
        super().__init__()
        self.ln1 = nn.LayerNorm(d)
        self.attn = SelfAttention(d, n_heads, dropout)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, ff_mult * d), nn.GELU(), nn.Linear(ff_mult * d, d), nn.Dropout(dropout))
        self.mod = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d)) if adaptive else None

    def zero_modulation(self) -> None:
        if self.mod is not None:
            nn.init.zeros_(self.mod[1].weight)
            nn.init.zeros_(self.mod[1].bias)

    def zero_residual(self) -> None:
        """Zero both residual branches' output layers: the block passes its input through unchanged (a block
        added to a trained network, which then computes what it did; the layers still get gradients)."""
        for layer in (self.attn.proj, self.mlp[2]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        if self.mod is None:
            x = x + self.attn(self.ln1(x))
            return x + self.mlp(self.ln2(x))
        b1, s1, g1, b2, s2, g2 = self.mod(cond)[:, None, :].chunk(6, dim=-1)
        x = x + (1 + g1) * self.attn(self.ln1(x) * (1 + s1) + b1)
        return x + (1 + g2) * self.mlp(self.ln2(x) * (1 + s2) + b2)


def _init_weights(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)


class Denoiser(nn.Module):
    """Text- and original-conditioned denoiser over one window (see the module docstring)."""

    def __init__(self, cfg: DenoiserConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or DenoiserConfig()
        d = cfg.d_model
        self.in_noisy = nn.Linear(FEATURES, d)
        self.in_original = nn.Linear(FEATURES, d)
        self.context_flag = nn.Parameter(torch.zeros(d))
        self.register_buffer("context_mask", (torch.arange(WINDOW) < CONTEXT).float()[:, None], persistent=False)
        self.t_embed = ScalarEmbedding(d)
        self.progress_embed = ScalarEmbedding(d, scale=100.0)
        self.text_proj = nn.Linear(TEXT_DIM, d)
        self.pos = nn.Parameter(torch.zeros(WINDOW + 1, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult, cfg.dropout, cfg.adaptive_norm)
                                    for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, FEATURES)
        self.part_head = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, NUM_PARTS)) if cfg.part_head else None
        _init_weights(self)
        nn.init.normal_(self.pos, std=0.02)
        for block in self.blocks:
            block.zero_modulation()

    def part_logits(self, text: torch.Tensor) -> torch.Tensor:
        """``text (B,384)`` -> ``(B, NUM_PARTS)`` logits of the parts the instruction edits (``part_head`` only)."""
        if self.part_head is None:
            raise ValueError("this denoiser has no part head (DenoiserConfig.part_head is false)")
        return self.part_head(self.text_proj(text))

    def forward(self, x_t: torch.Tensor, original: torch.Tensor, t: torch.Tensor, text: torch.Tensor,
                progress: torch.Tensor) -> torch.Tensor:
        """``x_t (B,16,84)`` noisy window (clean context in frames 0-1), ``original (B,16,84)`` clean original
        window, ``t (B,)`` float32 diffusion step, ``text (B,384)`` instruction embedding (zeros =
        unconditional), ``progress (B,)`` in [0, 1] -> ``(B,16,84)`` prediction."""
        frames = (self.in_noisy(x_t) + self.in_original(original)) * 0.5 + self.context_mask * self.context_flag
        cond = self.t_embed(t) + self.text_proj(text) + self.progress_embed(progress)
        h = self.drop(torch.cat([cond[:, None, :], frames], dim=1) + self.pos)
        for block in self.blocks:
            h = block(h, cond)
        return self.head(self.ln_f(h[:, 1:]))


class Coordinator(nn.Module):
    """Window discriminator: ``(x (B,16,84), t (B,)) -> (B,)`` logit, positive = natural motion."""

    def __init__(self, cfg: CoordinatorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or CoordinatorConfig()
        d = cfg.d_model
        self.in_motion = nn.Linear(FEATURES * (2 if cfg.velocity_features else 1), d)
        self.t_embed = ScalarEmbedding(d)
        self.pos = nn.Parameter(torch.zeros(WINDOW + 1, d))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult, cfg.dropout) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, 1))
        _init_weights(self)
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x (B,16,84)`` window features (noised to step ``t``), ``t (B,)`` float32 -> ``(B,)`` logit."""
        if self.cfg.velocity_features:
            vel = torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], dim=1) * VELOCITY_SCALE
            x = torch.cat([x, vel], dim=-1)                                    # (B, 16, 168)
        h = torch.cat([self.t_embed(t)[:, None, :], self.in_motion(x)], dim=1) + self.pos
        h = self.drop(h)
        for block in self.blocks:
            h = block(h)
        return self.head(self.ln_f(h[:, 1:]).mean(dim=1))[:, 0]


#: what the exported coordinator's ``grad`` output differentiates: the natural probability (the first
#: guidance rule) or the logit (model v2's rule, ``motionrefit_addon.core.guidance``; not saturated); the
#: manifest's ``constants.coordinator_gradient`` names it
GRADIENTS = COORDINATOR_GRADIENTS
#: the convention new exports get and torch-checkpoint evaluation uses (model v2's guidance rule)
GUIDANCE_GRADIENT = "logit"


def coordinator_score_and_grad(coordinator: Coordinator, x: torch.Tensor, t: torch.Tensor, of: str = "probability"):
    """Natural probability ``sigmoid(logit) (B,)`` and the gradient of the probability (``of="probability"``)
    or of the logit (``of="logit"``) with respect to ``x (B,16,84)``.

    Written with ``torch.func.grad`` so that ``make_fx`` can trace it into a plain graph for ONNX
    (the sampler's ``coordinator_grad_fn``). Windows are independent, so the gradient of the sum is each
    window's own gradient."""
    if of not in GRADIENTS:
        raise ValueError(f"coordinator gradient of {of!r}: use one of {GRADIENTS}")

    def total(xx):
        logit = coordinator(xx, t)
        return (torch.sigmoid(logit) if of == "probability" else logit).sum()

    grad = torch.func.grad(total)(x)
    return torch.sigmoid(coordinator(x, t)), grad


class CoordinatorGuidance(nn.Module):
    """``forward(x, t) -> (probability (B,), grad (B,16,84))``: the module the exporter traces."""

    def __init__(self, coordinator: Coordinator, of: str = "probability"):
        super().__init__()
        self.coordinator = coordinator
        self.of = of

    def forward(self, x: torch.Tensor, t: torch.Tensor):
        return coordinator_score_and_grad(self.coordinator, x, t, self.of)


# -- numpy adapters: torch modules as the sampler's injected functions ------------------------------------
def numpy_denoise_fn(denoiser: Denoiser, device: str | torch.device = "cpu"):
    """Wrap a denoiser as ``denoise_fn(x_t, original, t, text, progress) -> np.ndarray`` (eval mode, no grad)."""
    denoiser.eval()

    @torch.no_grad()
    def fn(x_t, original, t, text, progress):
        args = [torch.as_tensor(np.asarray(a, dtype=np.float32), device=device) for a in (x_t, original, t, text, progress)]
        return denoiser(*args).cpu().numpy()

    return fn


def numpy_coordinator_grad_fn(coordinator: Coordinator, device: str | torch.device = "cpu", of: str = "probability"):
    """Wrap a coordinator as ``coordinator_grad_fn(x, t) -> (score, grad)`` numpy arrays, ``grad`` of the
    probability or of the logit (``of``, as :func:`coordinator_score_and_grad`)."""
    coordinator.eval()

    def fn(x, t):
        xx = torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)
        tt = torch.as_tensor(np.asarray(t, dtype=np.float32), device=device)
        score, grad = coordinator_score_and_grad(coordinator, xx, tt, of)
        return score.detach().cpu().numpy(), grad.detach().cpu().numpy()

    return fn


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
