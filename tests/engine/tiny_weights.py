"""Tiny random-weight ONNX networks + manifest with the shipped graphs' exact interfaces.

``python tests/engine/tiny_weights.py OUT_DIR`` (needs the ``onnx`` package, .venv only) writes:

* ``text_encoder.onnx``: ``input_ids, attention_mask (B,S) int64 -> embedding (B,384)``: a 64-row
  random embedding table indexed by ``id mod 64``, masked mean, L2 normalisation;
* ``tokenizer.json``: a ``tokenizers`` word-level tokenizer (lower-cased whitespace words, hashed
  vocabulary of common instruction words, ``[UNK]``/``[PAD]``);
* ``denoiser.onnx``: ``x_t, original (B,16,84), t (B,), text (B,384), progress (B,) -> prediction
  (B,16,84)`` with ``prediction = original + 0.05 tanh(x_t A + text C + t u + progress v)`` (an
  "x0" model that edits a little, so the whole pipeline sees plausible motion);
* ``coordinator.onnx``: ``x (B,16,84), t (B,) -> score (B,), grad (B,16,84)`` with
  ``score = sigmoid(s * sum tanh(x w))`` and its exact analytic gradient;
* ``manifest.json`` in the :mod:`motionrefit_addon.core.weights` schema (sha256 of each file).

Deterministic: the same seed gives byte-identical files. The committed copy in
``tests/engine/data/tiny_weights/`` is what the tests use (also on the Blender 4.2 venv, which has
no ``onnx``); ``test_tiny_weights_regenerate`` checks it matches this script.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

COMMITTED = Path(__file__).resolve().parent / "data" / "tiny_weights"
VOCAB_WORDS = ("raise the left right arm arms hand hands leg legs higher lower walk run jump wave kick "
               "bend knee knees head turn slowly faster happy sad angry old up down a an with and of to "
               "swing more less forward backward step").split()
OPSET = 17


def _init(name: str, arr: np.ndarray):
    from onnx import numpy_helper
    return numpy_helper.from_array(np.ascontiguousarray(arr), name)


def _model(graph, path: Path) -> None:
    import onnx
    from onnx import helper
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="motionrefit-tests-tiny")
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())


def build_text_encoder(path: Path, rng: np.random.Generator, vocab: int = 64) -> None:
    from onnx import TensorProto, helper
    table = rng.standard_normal((vocab, 384)).astype(np.float32)
    nodes = [
        helper.make_node("Mod", ["input_ids", "vocab"], ["ids_mod"]),
        helper.make_node("Gather", ["table", "ids_mod"], ["tok"], axis=0),                 # (B,S,384)
        helper.make_node("Cast", ["attention_mask"], ["maskf"], to=TensorProto.FLOAT),      # (B,S)
        helper.make_node("Unsqueeze", ["maskf", "axis_last"], ["mask3"]),                   # (B,S,1)
        helper.make_node("Mul", ["tok", "mask3"], ["masked"]),
        helper.make_node("ReduceSum", ["masked", "axis1"], ["summed"], keepdims=0),         # (B,384)
        helper.make_node("ReduceSum", ["mask3", "axis1"], ["count"], keepdims=0),           # (B,1)
        helper.make_node("Max", ["count", "one"], ["count1"]),
        helper.make_node("Div", ["summed", "count1"], ["mean"]),
        helper.make_node("LpNormalization", ["mean"], ["embedding"], axis=-1, p=2),
    ]
    graph = helper.make_graph(
        nodes, "tiny_text_encoder",
        [helper.make_tensor_value_info("input_ids", TensorProto.INT64, ["B", "S"]),
         helper.make_tensor_value_info("attention_mask", TensorProto.INT64, ["B", "S"])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["B", 384])],
        initializer=[_init("table", table), _init("vocab", np.array(vocab, np.int64)),
                     _init("axis_last", np.array([-1], np.int64)), _init("axis1", np.array([1], np.int64)),
                     _init("one", np.array(1.0, np.float32))])
    _model(graph, path)


def build_tokenizer(path: Path) -> None:
    from tokenizers import Tokenizer, normalizers, pre_tokenizers
    from tokenizers.models import WordLevel
    vocab = {"[PAD]": 0, "[UNK]": 1}
    for w in VOCAB_WORDS:
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(WordLevel(vocab, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    path.write_text(tok.to_str(pretty=True), encoding="utf-8")


def build_denoiser(path: Path, rng: np.random.Generator) -> None:
    from onnx import TensorProto, helper
    a = (rng.standard_normal((84, 84)) * 0.1).astype(np.float32)
    c = (rng.standard_normal((384, 84)) * 0.5).astype(np.float32)
    u = (rng.standard_normal(84) * 0.01).astype(np.float32)
    v = (rng.standard_normal(84) * 0.5).astype(np.float32)
    nodes = [
        helper.make_node("MatMul", ["x_t", "A"], ["xa"]),                                   # (B,16,84)
        helper.make_node("MatMul", ["text", "C"], ["tc"]),                                  # (B,84)
        helper.make_node("Unsqueeze", ["tc", "axis1"], ["tc3"]),                            # (B,1,84)
        helper.make_node("Unsqueeze", ["t", "axes12"], ["t3"]),                             # (B,1,1)
        helper.make_node("Mul", ["t3", "u"], ["tu"]),
        helper.make_node("Unsqueeze", ["progress", "axes12"], ["p3"]),
        helper.make_node("Mul", ["p3", "v"], ["pv"]),
        helper.make_node("Add", ["xa", "tc3"], ["s1"]),
        helper.make_node("Add", ["s1", "tu"], ["s2"]),
        helper.make_node("Add", ["s2", "pv"], ["s3"]),
        helper.make_node("Tanh", ["s3"], ["th"]),
        helper.make_node("Mul", ["th", "scale"], ["delta"]),
        helper.make_node("Add", ["original", "delta"], ["prediction"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny_denoiser",
        [helper.make_tensor_value_info("x_t", TensorProto.FLOAT, ["B", 16, 84]),
         helper.make_tensor_value_info("original", TensorProto.FLOAT, ["B", 16, 84]),
         helper.make_tensor_value_info("t", TensorProto.FLOAT, ["B"]),
         helper.make_tensor_value_info("text", TensorProto.FLOAT, ["B", 384]),
         helper.make_tensor_value_info("progress", TensorProto.FLOAT, ["B"])],
        [helper.make_tensor_value_info("prediction", TensorProto.FLOAT, ["B", 16, 84])],
        initializer=[_init("A", a), _init("C", c), _init("u", u), _init("v", v),
                     _init("scale", np.array(0.05, np.float32)),
                     _init("axis1", np.array([1], np.int64)), _init("axes12", np.array([1, 2], np.int64))])
    _model(graph, path)


def build_coordinator(path: Path, rng: np.random.Generator) -> None:
    from onnx import TensorProto, helper
    w = (rng.standard_normal((84, 1)) * 0.2).astype(np.float32)
    s = np.array(0.05, np.float32)
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["h"]),                                      # (B,16,1)
        helper.make_node("Tanh", ["h"], ["th"]),
        helper.make_node("ReduceSum", ["th", "axes12"], ["z0"], keepdims=0),                # (B,)
        helper.make_node("Mul", ["z0", "s"], ["z1"]),
        helper.make_node("Mul", ["t", "zero"], ["t0"]),
        helper.make_node("Add", ["z1", "t0"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["score"]),
        # grad = score (1 - score) s (1 - th^2) w^T
        helper.make_node("Sub", ["one", "score"], ["oms"]),
        helper.make_node("Mul", ["score", "oms"], ["ds"]),
        helper.make_node("Mul", ["ds", "s"], ["dss"]),
        helper.make_node("Unsqueeze", ["dss", "axes12"], ["dss3"]),                         # (B,1,1)
        helper.make_node("Mul", ["th", "th"], ["th2"]),
        helper.make_node("Sub", ["one", "th2"], ["dth"]),                                   # (B,16,1)
        helper.make_node("Mul", ["dth", "wt"], ["g0"]),                                     # (B,16,84)
        helper.make_node("Mul", ["g0", "dss3"], ["grad"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny_coordinator",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 16, 84]),
         helper.make_tensor_value_info("t", TensorProto.FLOAT, ["B"])],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["B"]),
         helper.make_tensor_value_info("grad", TensorProto.FLOAT, ["B", 16, 84])],
        initializer=[_init("w", w), _init("wt", w.T.reshape(1, 1, 84).copy()), _init("s", s),
                     _init("zero", np.array(0.0, np.float32)), _init("one", np.array(1.0, np.float32)),
                     _init("axes12", np.array([1, 2], np.int64))])
    _model(graph, path)


def build_tiny_weights(out: Path, seed: int = 0) -> Path:
    """Write the tiny networks and their manifest into ``out``; returns ``out``."""
    from motionrefit_addon.core.skeleton import KEYPOINT_NAMES
    from motionrefit_addon.core.weights import MANIFEST_NAME, file_entry

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    build_text_encoder(out / "text_encoder.onnx", rng)
    build_tokenizer(out / "tokenizer.json")
    build_denoiser(out / "denoiser.onnx", rng)
    build_coordinator(out / "coordinator.onnx", rng)
    files = {role: file_entry(out, out / name) for role, name in (
        ("text_encoder", "text_encoder.onnx"), ("tokenizer", "tokenizer.json"),
        ("denoiser", "denoiser.onnx"), ("coordinator", "coordinator.onnx"))}
    manifest = {
        "format_version": 1,
        "model_version": "tiny-random-test",
        "files": files,
        "constants": {
            "fps": 10, "window": 16, "context": 2, "keypoints": list(KEYPOINT_NAMES),
            "feature_layout": "joint-major xyz",
            "normalizer": {"lo": [-1.5, -0.2, -1.5], "hi": [1.5, 2.2, 2.5]},
            "diffusion": {"num_steps": 100, "kind": "cosine", "prediction": "x0"},
            "text_dim": 384, "text_max_tokens": 128,
        },
        "sampler_defaults": {"steps": 4, "guidance": 2.0, "coordinator_strength": 0.1, "coordinator_steps": 2},
        "export": {"note": "tiny random-weight networks for tests (tests/engine/tiny_weights.py)"},
    }
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python tests/engine/tiny_weights.py OUT_DIR")
    print(build_tiny_weights(Path(sys.argv[1])))
