"""Weight-only compression of exported ONNX graphs (numpy graph surgery, deterministic).

Every transform stores a weight in fewer bits and rebuilds the float32 weight with plain ONNX
ops whose inputs are all constants (``Cast`` + ``Mul`` [+ ``Reshape``]); onnxruntime folds
them once when the session is created, so inference runs the original float32 kernels on the
de-quantised weights (no activation quantisation, which is what costs accuracy, see
``shared/reference/onnx-export-notes.md`` §2). The one exception is the embedding table:
it is never de-quantised as a whole; the graph gathers the int8 rows and their scales for the
requested token ids and multiplies only those.

Functions take and return ``onnx.ModelProto`` (the input is modified in place and returned).
Rounding is ``np.rint`` (half to even) on float64, so the same weights give the same bytes.
"""
from __future__ import annotations

from typing import Collection

import numpy as np
import onnx
from onnx import helper, numpy_helper

__all__ = [
    "quantize_embedding_rows",
    "quantize_matmul_weights",
    "initializer_bytes",
]


def _initializers(model: onnx.ModelProto) -> dict[str, onnx.TensorProto]:
    return {init.name: init for init in model.graph.initializer}


def _replace_initializer(model: onnx.ModelProto, name: str, new: list[onnx.TensorProto]) -> None:
    graph = model.graph
    kept = [init for init in graph.initializer if init.name != name]
    del graph.initializer[:]
    graph.initializer.extend(kept + new)


def _symmetric_int8(values: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 quantisation with one float32 scale per slice along ``axis``.

    Returns ``(q int8 same shape, scale float32 with ``axis`` kept as size 1)``;
    ``q * scale`` approximates ``values`` (zero rows get scale 1).
    """
    v = values.astype(np.float64)
    peak = np.max(np.abs(v), axis=axis, keepdims=True)
    scale = np.where(peak > 0, peak / 127.0, 1.0)
    q = np.clip(np.rint(v / scale), -127, 127).astype(np.int8)
    return q, scale.astype(np.float32)


def quantize_embedding_rows(model: onnx.ModelProto, table_name: str) -> onnx.ModelProto:
    """Store an embedding table ``(V, D)`` float32 as int8 with one float32 scale per row.

    Every ``Gather(table, ids)`` becomes ``Mul(Cast(Gather(q, ids)), Gather(scale, ids))``:
    ``V*D`` bytes + ``4*V`` bytes instead of ``4*V*D``; the relative error of a row is at most
    ``0.5/127`` of its largest entry.
    """
    inits = _initializers(model)
    if table_name not in inits:
        raise KeyError(f"no initializer named {table_name!r} in the graph")
    table = numpy_helper.to_array(inits[table_name])
    if table.ndim != 2:
        raise ValueError(f"{table_name!r} has shape {table.shape}, expected (V, D)")
    q, scale = _symmetric_int8(table, axis=1)
    q_name, s_name = f"{table_name}.int8", f"{table_name}.row_scale"
    _replace_initializer(
        model,
        table_name,
        [numpy_helper.from_array(q, q_name), numpy_helper.from_array(scale, s_name)],
    )
    graph = model.graph
    new_nodes: list[onnx.NodeProto] = []
    found = 0
    for node in graph.node:
        if node.op_type == "Gather" and node.input[0] == table_name:
            found += 1
            axis = next((a.i for a in node.attribute if a.name == "axis"), 0)
            if axis != 0:
                raise ValueError(f"Gather {node.name!r} on {table_name!r} uses axis {axis}, expected 0")
            ids = node.input[1]
            out = node.output[0]
            base = f"{node.name}.dq"
            new_nodes += [
                helper.make_node("Gather", [q_name, ids], [f"{base}.q"], name=f"{base}.gather_q", axis=0),
                helper.make_node("Cast", [f"{base}.q"], [f"{base}.f"], name=f"{base}.cast", to=onnx.TensorProto.FLOAT),
                helper.make_node("Gather", [s_name, ids], [f"{base}.s"], name=f"{base}.gather_s", axis=0),
                helper.make_node("Mul", [f"{base}.f", f"{base}.s"], [out], name=f"{base}.mul"),
            ]
        else:
            new_nodes.append(node)
    if not found:
        raise ValueError(f"no Gather reads {table_name!r}")
    del graph.node[:]
    graph.node.extend(new_nodes)
    return model


def quantize_matmul_weights(
    model: onnx.ModelProto,
    mode: str,
    *,
    block_size: int = 32,
    min_elements: int = 4096,
    only: Collection[str] | None = None,
) -> onnx.ModelProto:
    """Compress every constant 2-D right-hand MatMul weight ``(K, N)``.

    ``mode``:
      * ``"fp16"``: stored float16, ``Cast`` back to float32.
      * ``"int8-channel"``: int8 with one float32 scale per output column ``N``.
      * ``"int8-block"``: int8 with one float16 scale per ``block_size`` rows of each column
        (like onnxruntime's 8-bit ``MatMulNBits`` blocks), rebuilt with Reshape; weights whose
        ``K`` is not a multiple of ``block_size`` stay float32.

    Weights with fewer than ``min_elements`` entries are left float32 (scales would cost
    more than they save); with ``only``, just the MatMul nodes of those names are compressed.
    """
    if mode not in ("fp16", "int8-channel", "int8-block"):
        raise ValueError(f"unknown mode {mode!r}; use fp16, int8-channel or int8-block")
    graph = model.graph
    inits = _initializers(model)
    consumers: dict[str, int] = {}
    for node in graph.node:
        for name in node.input:
            consumers[name] = consumers.get(name, 0) + 1
    new_nodes: list[onnx.NodeProto] = []
    for node in graph.node:
        name = node.input[1] if node.op_type == "MatMul" else None
        weight = inits.get(name) if name else None
        if (weight is None or len(weight.dims) != 2 or int(np.prod(weight.dims)) < min_elements
                or (only is not None and node.name not in only)):
            new_nodes.append(node)
            continue
        if consumers.get(name, 0) != 1:
            raise ValueError(f"MatMul weight {name!r} is shared by several nodes; not supported")
        w = numpy_helper.to_array(weight)
        k, n = w.shape
        dq_name = f"{name}.dequantized"
        base = f"{node.name}.w"
        if mode == "fp16":
            stored = [numpy_helper.from_array(w.astype(np.float16), f"{name}.fp16")]
            nodes = [helper.make_node("Cast", [f"{name}.fp16"], [dq_name], name=f"{base}.cast", to=onnx.TensorProto.FLOAT)]
        elif mode == "int8-channel":
            q, scale = _symmetric_int8(w, axis=0)  # scale (1, N)
            stored = [numpy_helper.from_array(q, f"{name}.int8"), numpy_helper.from_array(scale, f"{name}.col_scale")]
            nodes = [
                helper.make_node("Cast", [f"{name}.int8"], [f"{base}.f"], name=f"{base}.cast", to=onnx.TensorProto.FLOAT),
                helper.make_node("Mul", [f"{base}.f", f"{name}.col_scale"], [dq_name], name=f"{base}.mul"),
            ]
        else:
            if k % block_size:  # e.g. an 84-feature input layer: leave it float32
                new_nodes.append(node)
                continue
            blocks = w.reshape(k // block_size, block_size, n)
            q, scale = _symmetric_int8(blocks, axis=1)  # scale (K/b, 1, N)
            scale16 = scale.astype(np.float16)
            # Re-round against the float16 scale actually stored, so q*scale16 is the best fit.
            q = np.clip(np.rint(blocks.astype(np.float64) / scale16.astype(np.float64)), -127, 127).astype(np.int8)
            shape = np.array([k, n], dtype=np.int64)
            stored = [
                numpy_helper.from_array(q, f"{name}.int8"),
                numpy_helper.from_array(scale16, f"{name}.block_scale"),
                numpy_helper.from_array(shape, f"{name}.shape"),
            ]
            nodes = [
                helper.make_node("Cast", [f"{name}.int8"], [f"{base}.f"], name=f"{base}.cast", to=onnx.TensorProto.FLOAT),
                helper.make_node("Cast", [f"{name}.block_scale"], [f"{base}.s"], name=f"{base}.cast_s", to=onnx.TensorProto.FLOAT),
                helper.make_node("Mul", [f"{base}.f", f"{base}.s"], [f"{base}.blocks"], name=f"{base}.mul"),
                helper.make_node("Reshape", [f"{base}.blocks", f"{name}.shape"], [dq_name], name=f"{base}.reshape"),
            ]
        _replace_initializer(model, name, stored)
        new_nodes += nodes
        rewired = onnx.NodeProto()
        rewired.CopyFrom(node)
        rewired.input[1] = dq_name
        new_nodes.append(rewired)
    del graph.node[:]
    graph.node.extend(new_nodes)
    return model


def initializer_bytes(model: onnx.ModelProto) -> int:
    """Total raw size of all initializers, bytes."""
    return sum(numpy_helper.to_array(i).nbytes for i in model.graph.initializer)
