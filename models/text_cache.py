"""Instruction embeddings for training: the shipped text encoder, cached per unique instruction.

Training must see exactly the numbers the add-on computes, so embeddings come from
``motionrefit_addon.core.text.TextEncoder`` on the shipped ``motionrefit_addon/weights`` files
(``text_encoder`` + ``tokenizer`` roles of the manifest). Each unique instruction is embedded once
per process (in memory) and persisted across runs in ``cache/text/`` by the encoder's own
``embed_cached`` (keyed by the encoder files' sha256, so a new encoder never reuses stale vectors).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .data.paths import CACHE

TEXT_DIM = 384
EmbedFn = Callable[[Sequence[str]], np.ndarray]


class InstructionEmbeddings:
    """``embeddings(list[str]) -> (N, 384) float32``, computing each unique text once with ``embed_fn``."""

    def __init__(self, embed_fn: EmbedFn):
        self._embed_fn = embed_fn
        self._cache: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._cache)

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        texts = list(texts)
        missing = sorted({t for t in texts if t not in self._cache})
        if missing:
            vectors = np.asarray(self._embed_fn(missing), dtype=np.float32)
            if vectors.shape != (len(missing), TEXT_DIM):
                raise ValueError(f"text embedder returned {vectors.shape}, expected ({len(missing)}, {TEXT_DIM})")
            self._cache.update(zip(missing, vectors))
        if not texts:
            return np.zeros((0, TEXT_DIM), np.float32)
        return np.stack([self._cache[t] for t in texts])

    @classmethod
    def shipped(cls, weights_folder: Path | None = None, cache_dir: Path | None = None,
                threads: int = 1) -> "InstructionEmbeddings":
        """Embeddings from the shipped text encoder (verified by the weights manifest)."""
        from motionrefit_addon.core.text import TextEncoder
        from motionrefit_addon.core.weights import load_manifest

        encoder = TextEncoder.from_manifest(load_manifest(weights_folder), threads=threads)
        cache_dir = Path(cache_dir) if cache_dir is not None else CACHE / "text"
        return cls(lambda texts: encoder.embed_cached(texts, cache_dir))
