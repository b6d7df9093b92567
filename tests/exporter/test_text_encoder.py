"""core/text.py TextEncoder on the shipped encoder (no torch): input checks, batching, cache."""
from __future__ import annotations

import numpy as np
import pytest

from exporter.instructions import PARITY_INSTRUCTIONS
from motionrefit_addon.core.text import MAX_TOKENS, TextEncoder
from motionrefit_addon.core.weights import load_manifest


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder.from_manifest(load_manifest())


@pytest.mark.parametrize("blank", ["", " ", "   \t\n"])
def test_blank_instruction_raises(encoder, blank):
    with pytest.raises(ValueError, match="empty or only whitespace"):
        encoder.embed(["wave", blank])


def test_bad_argument_types(encoder):
    with pytest.raises(ValueError, match="list of strings"):
        encoder.embed("wave")
    with pytest.raises(ValueError, match="is a int"):
        encoder.embed(["wave", 3])
    assert encoder.embed([]).shape == (0, 384)


def test_batching_and_order_do_not_change_embeddings(encoder):
    texts = list(PARITY_INSTRUCTIONS[:12])
    together = encoder.embed(texts)
    one_by_one = np.concatenate([encoder.embed([t]) for t in texts])
    np.testing.assert_allclose(together, one_by_one, atol=2e-6)
    reversed_ = encoder.embed(texts[::-1])[::-1]
    np.testing.assert_allclose(together, reversed_, atol=2e-6)
    # Many small batches (by count and by the token budget, incl. 128-token texts).
    small = TextEncoder(encoder.onnx_path, encoder.tokenizer_path, batch_size=3)
    everything = list(PARITY_INSTRUCTIONS)
    np.testing.assert_allclose(small.embed(everything), encoder.embed(everything), atol=2e-6)
    np.testing.assert_allclose(small.embed(everything)[:12], together, atol=2e-6)


def test_meaning_is_preserved(encoder):
    a, b, c = encoder.embed(["raise the left arm", "lift your left arm up", "walk like a zombie"])
    assert a @ b > a @ c + 0.2


def test_truncation_at_128_tokens(encoder):
    long_text = " ".join(["left"] * 300)
    ids, mask = encoder.tokenize([long_text, "wave"])
    assert ids.shape == (2, MAX_TOKENS) and mask[0].sum() == MAX_TOKENS and mask[1].sum() == 3
    assert ids[0, 0] == 101 and ids[0, -1] == 102          # [CLS] ... [SEP] kept after truncation
    longer = encoder.embed([long_text + " jump jump jump"])
    np.testing.assert_allclose(longer, encoder.embed([long_text]), atol=1e-6)


def test_embed_cached(encoder, tmp_path):
    texts = ["wave with the right hand", "jump", "wave with the right hand"]
    first = encoder.embed_cached(texts, tmp_path)
    files = list(tmp_path.glob("text-*.npz"))
    assert len(files) == 1 and encoder.sha256[:16] in files[0].name
    np.testing.assert_allclose(first, encoder.embed(texts), atol=1e-6)
    with np.load(files[0]) as data:
        assert len(data.files) == 2
    stamp = files[0].stat().st_mtime_ns
    again = encoder.embed_cached(texts[:2], tmp_path)           # all cached: file not rewritten
    assert files[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again, first[:2])
    more = encoder.embed_cached(["kick", "jump"], tmp_path)
    np.testing.assert_array_equal(more[1], first[1])
    with np.load(files[0]) as data:
        assert len(data.files) == 3
