"""Sentence embeddings of edit instructions: the shipped all-MiniLM-L6-v2 ONNX graph.

:class:`TextEncoder` tokenises with the ``tokenizers`` library (the shipped ``tokenizer.json``:
BERT uncased word pieces, at most :data:`MAX_TOKENS` tokens including ``[CLS]``/``[SEP]``,
longer texts truncated, a batch padded to its longest member) and runs the ONNX graph
(mean pooling over real tokens and L2 normalisation are inside the graph) on onnxruntime's
CPU provider. Training embeds its instructions with this same class and file, so the
network learns exactly the numbers the add-on computes.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from .weights import WeightsError, open_session, sha256_of

TEXT_DIM = 384
MAX_TOKENS = 128
PAD_ID = 0
TOKENS_PER_BATCH = 2048  #: padded tokens per onnxruntime call (batches of similar-length texts)
INPUT_NAMES = ("input_ids", "attention_mask")
OUTPUT_NAME = "embedding"


def load_tokenizer(tokenizer_path: Path | str, max_tokens: int = MAX_TOKENS):
    """A ``tokenizers.Tokenizer`` from ``tokenizer_path`` with truncation to ``max_tokens`` and
    padding to the longest text of a batch (pad id 0). Unreadable file -> :class:`WeightsError`."""
    from tokenizers import Tokenizer

    path = Path(tokenizer_path)
    if not path.is_file():
        raise WeightsError(path, "is missing")
    try:
        tok = Tokenizer.from_file(str(path))
    except Exception as exc:
        raise WeightsError(path, "does not load", f"tokenizers: {exc}") from exc
    tok.enable_truncation(max_length=max_tokens)
    tok.enable_padding(pad_id=PAD_ID, pad_token="[PAD]")  # no length: pad to the batch's longest
    return tok


class TextEncoder:
    """``TextEncoder(onnx_path, tokenizer_path, threads=1).embed(texts) -> (N, 384) float32``.

    Rows are L2-normalised (norm 1 within float32 rounding). Texts are sorted by token length and
    run in batches of at most ``batch_size`` texts and :data:`TOKENS_PER_BATCH` padded tokens;
    results do not depend on the batching beyond float rounding (~1e-7).
    """

    def __init__(self, onnx_path: Path | str, tokenizer_path: Path | str, threads: int = 1, batch_size: int = 64):
        self.onnx_path = Path(onnx_path)
        self.tokenizer_path = Path(tokenizer_path)
        self.batch_size = int(batch_size)
        self.tokenizer = load_tokenizer(self.tokenizer_path)
        self.session = open_session(self.onnx_path, threads=threads)
        names = tuple(i.name for i in self.session.get_inputs())
        outputs = [o.name for o in self.session.get_outputs()]
        if sorted(names) != sorted(INPUT_NAMES) or outputs != [OUTPUT_NAME]:
            raise WeightsError(self.onnx_path, "is not a text encoder",
                               f"inputs {names} / outputs {outputs}, expected {INPUT_NAMES} / ['{OUTPUT_NAME}']")
        width = self.session.get_outputs()[0].shape[-1]
        if width != TEXT_DIM:
            raise WeightsError(self.onnx_path, "is not a 384-d text encoder", f"its embedding has {width} columns")
        self._sha256: str | None = None

    @classmethod
    def from_manifest(cls, manifest, threads: int = 1) -> "TextEncoder":
        """The encoder named by a :class:`core.weights.Manifest`."""
        return cls(manifest.path("text_encoder"), manifest.path("tokenizer"), threads=threads)

    @property
    def sha256(self) -> str:
        """sha256 of the ONNX file and tokenizer together (the cache key of :meth:`embed_cached`)."""
        if self._sha256 is None:
            self._sha256 = hashlib.sha256(
                (sha256_of(self.onnx_path) + sha256_of(self.tokenizer_path)).encode()
            ).hexdigest()
        return self._sha256

    # -- embedding --------------------------------------------------------------------------
    def tokenize(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """``(input_ids, attention_mask)``, each ``(N, S)`` int64, S <= 128 (no blank check)."""
        encodings = self.tokenizer.encode_batch(list(texts))
        ids = np.array([e.ids for e in encodings], dtype=np.int64)
        mask = np.array([e.attention_mask for e in encodings], dtype=np.int64)
        return ids, mask

    def embed_unchecked(self, texts: Sequence[str]) -> np.ndarray:
        """Like :meth:`embed` but accepts blank texts (they embed ``[CLS] [SEP]``); for parity checks."""
        texts = list(texts)
        out = np.zeros((len(texts), TEXT_DIM), dtype=np.float32)
        # Batch texts of similar token length together so little compute goes to padding.
        lengths = [sum(e.attention_mask) for e in self.tokenizer.encode_batch(texts)] if len(texts) > 1 else [0]
        order = sorted(range(len(texts)), key=lambda i: (lengths[i], i))
        batches: list[list[int]] = [[]]
        for i in order:  # ascending length: the newest text is the batch's longest
            rows = batches[-1]
            if rows and (len(rows) >= self.batch_size or (len(rows) + 1) * lengths[i] > TOKENS_PER_BATCH):
                batches.append(rows := [])
            rows.append(i)
        for rows in batches:
            ids, mask = self.tokenize([texts[i] for i in rows])
            (emb,) = self.session.run([OUTPUT_NAME], {"input_ids": ids, "attention_mask": mask})
            out[rows] = emb
        return out

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """``(N, 384)`` float32 L2-normalised embeddings of ``texts`` (a list of str).

        Raises ``ValueError`` for a non-list / non-str entry or an empty/whitespace-only text
        (it carries no instruction; the caller should ask the user for one)."""
        if isinstance(texts, str):
            raise ValueError("TextEncoder.embed takes a list of strings, not a single string; wrap it: embed([text])")
        texts = list(texts)
        for i, text in enumerate(texts):
            if not isinstance(text, str):
                raise ValueError(f"instruction {i} is a {type(text).__name__}, expected str")
            if not text.strip():
                raise ValueError(
                    f"instruction {i} is empty or only whitespace ({text!r}); "
                    "type what should change, e.g. 'wave with the right hand'"
                )
        if not texts:
            return np.zeros((0, TEXT_DIM), dtype=np.float32)
        return self.embed_unchecked(texts)

    def embed_cached(self, texts: Sequence[str], cache_dir: Path | str) -> np.ndarray:
        """:meth:`embed` with an on-disk cache ``cache_dir/text-<sha256[:16]>.npz`` (one per encoder
        file + tokenizer, keys are sha256 of each text); only texts not cached yet are run.
        The cache file is rewritten atomically when new texts were embedded."""
        texts = list(texts)
        cache_dir = Path(cache_dir)
        path = cache_dir / f"text-{self.sha256[:16]}.npz"
        keys = [hashlib.sha256(t.encode("utf-8")).hexdigest() for t in texts]
        cached: dict[str, np.ndarray] = {}
        if path.is_file():
            with np.load(path) as data:
                cached = {k: data[k] for k in data.files}
        missing = sorted({k: t for k, t in zip(keys, texts) if k not in cached}.items())
        if missing:
            new = self.embed([t for _, t in missing])
            cached.update({k: row for (k, _), row in zip(missing, new)})
            cache_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".npz")
            os.close(fd)
            try:
                np.savez(tmp, **cached)
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.remove(tmp)
        if not texts:
            return np.zeros((0, TEXT_DIM), dtype=np.float32)
        return np.stack([cached[k] for k in keys]).astype(np.float32)
