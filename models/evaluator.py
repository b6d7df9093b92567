"""A small TMR-style retrieval model: the feature extractor of the evaluation (never shipped).

Motion side: a transformer over a canonical keypoint window ``(B, F, 28, 3)`` (metres, Y-up, the
window expressed in its first frame, see ``motionrefit_addon.core.canonical``), F <= ``max_frames``
at the model rate (10 fps). Per-frame input: the 28 keypoints with the pelvis' ground position
subtracted (84), their frame-to-frame velocities (84) and the pelvis position (3). A learned
``[CLS]`` token is read out and projected to a ``latent``-dim embedding (deterministic, the
equivalent of TMR's ``sample_mean=True``).

Text side: the frozen MiniLM sentence embedding ``(B, 384)`` of ``motionrefit_addon.core.text``
through a 2-layer MLP to the same latent space.

Loss: TMR's symmetric InfoNCE with filtering: negatives whose captions have a text-embedding cosine
above ``2 * threshold_selfsim - 1`` are masked out (our captions are templated, many are equal).

Retrieval metrics use L2-normalised latents; FID and diversity use the raw latents, as the
paper's TMR-based metrics do.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

NUM_KEYPOINTS = 28
TEXT_DIM = 384
INPUT_DIM = NUM_KEYPOINTS * 3 * 2 + 3


@dataclass
class EvaluatorConfig:
    max_frames: int = 32
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    ff_mult: int = 2
    dropout: float = 0.1
    latent: int = 64
    temperature: float = 0.1
    threshold_selfsim: float = 0.975  # mask negatives with caption cosine > 0.95 (near-identical only)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "EvaluatorConfig":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        if set(d) - known:
            raise ValueError(f"unknown EvaluatorConfig keys {sorted(set(d) - known)}; known: {sorted(known)}")
        return cls(**d)


def motion_features(kp: torch.Tensor) -> torch.Tensor:
    """``(B, F, 28, 3)`` canonical keypoints (metres) -> ``(B, F, 171)`` encoder inputs."""
    b, f = kp.shape[:2]
    root = kp[:, :, 0, :]                                          # (B, F, 3)
    ground = torch.stack([root[..., 0], torch.zeros_like(root[..., 1]), root[..., 2]], dim=-1)
    local = kp - ground[:, :, None, :]
    vel = torch.cat([torch.zeros_like(kp[:, :1]), kp[:, 1:] - kp[:, :-1]], dim=1) * 10.0  # ~m/s at 10 fps
    return torch.cat([local.reshape(b, f, -1), vel.reshape(b, f, -1), root], dim=-1)


class MotionEncoder(nn.Module):
    """``(B, F, 28, 3)`` canonical keypoints -> ``(B, latent)``."""

    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.inp = nn.Linear(INPUT_DIM, d)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.randn(cfg.max_frames + 1, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, cfg.ff_mult * d, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(d)
        self.out = nn.Linear(d, cfg.latent)

    def forward(self, kp: torch.Tensor) -> torch.Tensor:
        b, f = kp.shape[:2]
        if f > self.cfg.max_frames:
            raise ValueError(f"evaluator windows hold at most {self.cfg.max_frames} frames, got {f}")
        h = torch.cat([self.cls.expand(b, 1, -1), self.inp(motion_features(kp))], dim=1) + self.pos[: f + 1]
        return self.out(self.ln(self.encoder(h)[:, 0]))


class TextProjector(nn.Module):
    """``(B, 384)`` frozen sentence embeddings -> ``(B, latent)``."""

    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(TEXT_DIM, 2 * cfg.d_model), nn.GELU(), nn.Dropout(cfg.dropout),
                                 nn.Linear(2 * cfg.d_model, cfg.latent))

    def forward(self, text: torch.Tensor) -> torch.Tensor:
        return self.mlp(text)


class RetrievalEvaluator(nn.Module):
    def __init__(self, cfg: EvaluatorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or EvaluatorConfig()
        self.motion = MotionEncoder(cfg)
        self.text = TextProjector(cfg)

    def contrastive_loss(self, kp: torch.Tensor, text_emb: torch.Tensor) -> torch.Tensor:
        """TMR's InfoNCE with filtering of near-duplicate captions; ``kp (B,F,28,3)``, ``text_emb (B,384)``."""
        zm = F.normalize(self.motion(kp), dim=-1)
        zt = F.normalize(self.text(text_emb), dim=-1)
        sim = zm @ zt.T / self.cfg.temperature
        selfsim = text_emb @ text_emb.T
        selfsim = selfsim - torch.diag(torch.diag(selfsim))
        sim = sim.masked_fill(selfsim > 2 * self.cfg.threshold_selfsim - 1, float("-inf"))
        labels = torch.arange(len(kp), device=kp.device)
        return (F.cross_entropy(sim, labels) + F.cross_entropy(sim.T, labels)) / 2

    # -- numpy helpers (eval mode, no grad) -------------------------------------------------------------
    @torch.no_grad()
    def embed_motions(self, kp: np.ndarray, batch: int = 256) -> np.ndarray:
        """``(N, F, 28, 3)`` canonical keypoints -> ``(N, latent)`` float64 raw latents."""
        was = self.training
        self.eval()
        out = [self.motion(torch.as_tensor(np.asarray(kp[i:i + batch], dtype=np.float32))).double().numpy()
               for i in range(0, len(kp), batch)]
        self.train(was)
        return np.concatenate(out) if out else np.zeros((0, self.cfg.latent))

    @torch.no_grad()
    def embed_texts(self, text_emb: np.ndarray) -> np.ndarray:
        """``(N, 384)`` sentence embeddings -> ``(N, latent)`` float64 raw latents."""
        was = self.training
        self.eval()
        out = self.text(torch.as_tensor(np.asarray(text_emb, dtype=np.float32))).double().numpy()
        self.train(was)
        return out

    # -- persistence ------------------------------------------------------------------------------------
    def save(self, path, meta: dict | None = None) -> None:
        """Write config + fp32 weights (+ ``meta``, e.g. training command and scores) to one ``.pt`` file."""
        torch.save({"config": self.cfg.to_dict(), "state_dict": self.state_dict(), "meta": dict(meta or {})}, path)

    @classmethod
    def load(cls, path) -> tuple["RetrievalEvaluator", dict]:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        model = cls(EvaluatorConfig.from_dict(blob["config"]))
        model.load_state_dict(blob["state_dict"])
        model.eval()
        return model, blob.get("meta", {})
