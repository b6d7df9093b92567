"""Text-encoder export: a tiny random BERT through the real exporter (parity, dynamic axes,
byte-identical re-export), the quantisers' error bounds, and the shipped encoder's parity on the
50 fixed instructions against torch float32."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from exporter import quantize, text_encoder as te  # noqa: E402
from exporter.instructions import PARITY_INSTRUCTIONS  # noqa: E402
from motionrefit_addon.core.weights import load_manifest, open_session  # noqa: E402

pytestmark = pytest.mark.torch


def _tiny_bert(seed: int = 0):
    from transformers import BertConfig, BertModel

    torch.manual_seed(seed)
    cfg = BertConfig(vocab_size=300, hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                     intermediate_size=64, max_position_embeddings=64, attn_implementation="eager")
    return BertModel(cfg).eval()


@pytest.fixture(scope="module")
def tiny_exports(tmp_path_factory):
    """The tiny model exported twice (separate exporter runs) in the shipped variant, plus fp32."""
    out = tmp_path_factory.mktemp("tiny-text")
    bert = _tiny_bert()
    tok = te.minilm_dir() / "tokenizer.json"
    a = te.export_text_encoder(out / "a", bert=bert, tokenizer_src=tok)
    b = te.export_text_encoder(out / "b", bert=_tiny_bert(), tokenizer_src=tok)
    f = te.export_text_encoder(out / "fp32", variant="fp32", bert=bert, tokenizer_src=tok)
    return bert, a, b, f


def _batch(seed, batch, seq, vocab=300):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(103, vocab, (batch, seq), generator=g)
    ids[:, 0] = 101
    lengths = torch.randint(2, seq + 1, (batch,), generator=g)
    mask = (torch.arange(seq)[None] < lengths[:, None]).long()
    ids = ids * mask
    ids[torch.arange(batch), lengths - 1] = 102
    return ids, mask


def test_tiny_export_matches_torch_for_any_batch_and_length(tiny_exports):
    bert, _, _, (fp32_path, _) = tiny_exports
    embedder = te.build_embedder(bert=bert)
    sess = open_session(fp32_path)
    for seed, (batch, seq) in enumerate([(1, 2), (3, 9), (5, 40)]):
        ids, mask = _batch(seed, batch, seq)
        with torch.no_grad():
            ref = embedder(ids, mask).numpy()
        got = sess.run(["embedding"], {"input_ids": ids.numpy(), "attention_mask": mask.numpy()})[0]
        assert got.shape == (batch, 32)
        np.testing.assert_allclose(got, ref, atol=2e-6)
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_padding_does_not_change_the_embedding(tiny_exports):
    _, (path, _), _, _ = tiny_exports
    sess = open_session(path)
    ids, mask = _batch(7, 1, 6)
    padded_ids = np.concatenate([ids.numpy(), np.zeros((1, 10), np.int64)], axis=1)
    padded_mask = np.concatenate([mask.numpy(), np.zeros((1, 10), np.int64)], axis=1)
    a = sess.run(None, {"input_ids": ids.numpy(), "attention_mask": mask.numpy()})[0]
    b = sess.run(None, {"input_ids": padded_ids, "attention_mask": padded_mask})[0]
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_export_is_byte_identical(tiny_exports):
    _, (onnx_a, tok_a), (onnx_b, tok_b), _ = tiny_exports
    assert onnx_a.read_bytes() == onnx_b.read_bytes()
    assert tok_a.read_bytes() == tok_b.read_bytes()
    assert b"/work/" not in onnx_a.read_bytes() and b"stack_trace" not in onnx_a.read_bytes()


def test_shipped_variant_on_tiny_model_is_close_and_smaller(tiny_exports):
    bert, (q_path, _), _, (f_path, _) = tiny_exports
    sess_q, sess_f = open_session(q_path), open_session(f_path)
    ids, mask = _batch(3, 6, 20)
    feeds = {"input_ids": ids.numpy(), "attention_mask": mask.numpy()}
    cos = np.sum(sess_q.run(None, feeds)[0] * sess_f.run(None, feeds)[0], axis=1)
    assert cos.min() > 0.999
    assert q_path.stat().st_size < 0.85 * f_path.stat().st_size
    inits = {i.name: i for i in onnx.load(str(q_path)).graph.initializer}
    assert te.WORD_EMBEDDINGS not in inits
    assert inits[te.WORD_EMBEDDINGS + ".int8"].data_type == onnx.TensorProto.INT8


def test_embedding_row_quantisation_error_bound():
    rng = np.random.default_rng(0)
    table = (rng.standard_normal((50, 16)) * rng.uniform(0.01, 3, (50, 1))).astype(np.float32)
    table[3] = 0.0
    ids = np.array([[0, 3, 49, 7]], np.int64)
    graph = onnx.helper.make_graph(
        [onnx.helper.make_node("Gather", ["table", "ids"], ["out"], name="g", axis=0)], "g",
        [onnx.helper.make_tensor_value_info("ids", onnx.TensorProto.INT64, [1, 4])],
        [onnx.helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, [1, 4, 16])],
        [onnx.numpy_helper.from_array(table, "table")])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    model.ir_version = 8
    quantize.quantize_embedding_rows(model, "table")
    onnx.checker.check_model(model)
    import onnxruntime as ort

    out = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"ids": ids})[0]
    peak = np.abs(table[ids[0]]).max(axis=1, keepdims=True)
    assert np.all(np.abs(out[0] - table[ids[0]]) <= 0.5 / 127 * peak + 1e-7)
    np.testing.assert_array_equal(out[0, 1], 0.0)
    assert quantize.initializer_bytes(model) < table.nbytes / 3


@pytest.mark.parametrize("mode,bound", [("fp16", 1e-3), ("int8-channel", 0.5 / 127), ("int8-block", 0.5 / 127)])
def test_matmul_weight_quantisation(mode, bound):
    rng = np.random.default_rng(1)
    w = rng.standard_normal((64, 24)).astype(np.float32)
    x = rng.standard_normal((5, 64)).astype(np.float32)
    graph = onnx.helper.make_graph(
        [onnx.helper.make_node("MatMul", ["x", "w"], ["y"], name="mm")], "m",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [5, 64])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [5, 24])],
        [onnx.numpy_helper.from_array(w, "w")])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    model.ir_version = 8
    quantize.quantize_matmul_weights(model, mode, block_size=32, min_elements=16)
    onnx.checker.check_model(model)
    assert "w" not in {i.name for i in model.graph.initializer}
    import onnxruntime as ort

    y = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    # |x (w_q - w)| <= sum|x| * max|w_q - w| with the per-mode relative weight error bound
    assert np.abs(y - x @ w).max() <= (np.abs(x).sum(1).max() * bound * np.abs(w).max() * 1.01)
    assert np.abs(y - x @ w).max() > 0          # it really was quantised


def test_shipped_text_encoder_parity_on_the_50_instructions():
    """The committed file: cosine >= 0.999 to torch float32 on every one of the 50 instructions (and
    the blank ones at graph level), identical token ids to the Hugging Face tokenizer."""
    manifest = load_manifest()
    parity = te.text_parity(manifest.path("text_encoder"), manifest.path("tokenizer"), repeats=0)
    assert len(PARITY_INSTRUCTIONS) == 50
    assert parity.tokens_match
    assert parity.min_cosine >= 0.999 and parity.blank_min_cosine >= 0.999, parity.row()
    assert parity.mean_cosine >= 0.9995
