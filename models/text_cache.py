"""Instruction embeddings for training: the shipped text encoder, cached per unique instruction.

Training must see exactly the numbers the add-on computes, so embeddings come from
``motionrefit_addon.core.text.TextEncoder`` on the shipped ``motionrefit_addon/weights`` files
(``text_encoder`` + ``tokenizer`` roles of the manifest). Each unique instruction is embedded once and
kept in memory. The sampler's phrasings make most instructions new for thousands of steps (5,120 samples
held 2,867 distinct sentences), and the encoder costs more per sentence than a denoiser training step
per sample, so the table is also stored on disk, ``cache/text/instructions-<encoder sha256[:16]>.npz``
(keyed by the encoder and tokenizer files, so a new encoder never reuses stale vectors), loaded at start
and rewritten by :meth:`InstructionEmbeddings.save` (training calls it at every checkpoint).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .data.paths import CACHE

TEXT_DIM = 384
EmbedFn = Callable[[Sequence[str]], np.ndarray]


class InstructionEmbeddings:
    """``embeddings(list[str]) -> (N, 384) float32``, computing each unique text once with ``embed_fn``.

    ``store``: optional ``.npz`` file holding the table between runs (see the module docstring)."""

    def __init__(self, embed_fn: EmbedFn, store: Path | str | None = None):
        self._embed_fn = embed_fn
        self._cache: dict[str, np.ndarray] = {}
        self.store = Path(store) if store is not None else None
        self._saved = 0
        if self.store is not None and self.store.is_file():
            with np.load(self.store, allow_pickle=False) as data:
                self._cache = dict(zip(data["texts"].tolist(), data["vectors"].astype(np.float32)))
            self._saved = len(self._cache)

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

    def add(self, texts: Sequence[str], vectors: np.ndarray) -> None:
        """Take precomputed embeddings (e.g. a corpus pack's table, computed by the same encoder); they are
        not written to ``store`` unless other new texts are."""
        vectors = np.asarray(vectors, dtype=np.float32)
        if vectors.shape != (len(texts), TEXT_DIM):
            raise ValueError(f"embedding table of shape {vectors.shape} for {len(texts)} texts, "
                             f"expected ({len(texts)}, {TEXT_DIM})")
        before = len(self._cache)
        self._cache.update(zip(texts, vectors))
        self._saved += len(self._cache) - before

    def save(self) -> None:
        """Write the table to ``store`` atomically (no-op without a store or when nothing is new)."""
        if self.store is None or len(self._cache) == self._saved:
            return
        self.store.parent.mkdir(parents=True, exist_ok=True)
        texts = sorted(self._cache)
        fd, tmp = tempfile.mkstemp(dir=self.store.parent, suffix=".npz")
        os.close(fd)
        try:
            np.savez(tmp, texts=np.array(texts, dtype=str), vectors=np.stack([self._cache[t] for t in texts]))
            os.replace(tmp, self.store)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        self._saved = len(texts)

    @classmethod
    def shipped(cls, weights_folder: Path | None = None, threads: int = 1,
                cache_dir: Path | None = CACHE / "text") -> "InstructionEmbeddings":
        """Embeddings from the shipped text encoder (verified by the weights manifest), stored under
        ``cache_dir`` (``None``: memory only)."""
        from motionrefit_addon.core.text import TextEncoder
        from motionrefit_addon.core.weights import load_manifest

        encoder = TextEncoder.from_manifest(load_manifest(weights_folder), threads=threads)
        store = None if cache_dir is None else Path(cache_dir) / f"instructions-{encoder.sha256[:16]}.npz"
        return cls(encoder.embed, store)
