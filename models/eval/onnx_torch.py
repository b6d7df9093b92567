"""Run an exported ONNX network in torch eager: the benchmark's reference loop on the shipped weights.

The speed benchmark compares the add-on's sampler with the reference implementation's loop (torch eager,
100 DDPM steps, unbatched guidance, :mod:`.reference_loop`) *with the same weights*. The shipped weights are
ONNX files (``motionrefit_addon/weights``); this module evaluates such a graph node by node with torch ops,
so the reference row runs on a fresh clone, without the training checkpoint the weights were exported from:

* :class:`OnnxModule` -- an ``nn.Module`` whose ``forward`` interprets the graph (the ops the exporter emits
  for the denoiser and the coordinator's gradient graph; anything else raises ``NotImplementedError``);
* :func:`denoiser_from_onnx` -- ``module(x_t, original, t, text, progress) -> prediction``;
* :func:`coordinator_from_onnx` -- ``module(x, t) -> logit`` with autograd: the graph's own ``grad`` output is
  the backward pass (of the logit or of the probability, the weights' ``constants.coordinator_gradient``), so
  the reference loop's ``sigmoid(logit).backward()`` reads the exported gradient.

Both are checked against onnxruntime on random inputs when built (:func:`parity`; ``ValueError`` if they
disagree). Imports torch and onnx; never used by the add-on.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F


def _attrs(node) -> dict:
    from onnx import helper
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _ints(t) -> list[int]:
    return [int(v) for v in torch.as_tensor(t).reshape(-1).tolist()]


def _reshape(x, shape, allowzero=0):
    dims = _ints(shape)
    if not allowzero:
        dims = [x.shape[i] if d == 0 else d for i, d in enumerate(dims)]
    return x.reshape(dims)


def _slice(x, starts, ends, axes=None, steps=None):
    starts, ends = _ints(starts), _ints(ends)
    axes = _ints(axes) if axes is not None else list(range(len(starts)))
    steps = _ints(steps) if steps is not None else [1] * len(starts)
    index = [slice(None)] * x.dim()
    for s, e, a, st in zip(starts, ends, axes, steps):
        if st != 1:
            raise NotImplementedError("Slice with a step other than 1")
        n = x.shape[a]
        s = max(0, min(n, s + n if s < 0 else s))
        e = max(0, min(n, e + n if e < 0 else e))
        index[a] = slice(s, e)
    return x[tuple(index)]


def _split(x, split=None, *, axis=0, num_outputs=None, n_out=1):
    if split is not None:
        return torch.split(x, _ints(split), dim=axis)
    parts = num_outputs or n_out
    return torch.chunk(x, parts, dim=axis)


def _reduce(fn, x, axes=None, *, keepdims=1, noop_with_empty_axes=0):
    dims = _ints(axes) if axes is not None else []
    if not dims:
        if noop_with_empty_axes:
            return x
        dims = list(range(x.dim()))
    return fn(x, dim=dims, keepdim=bool(keepdims))


def _gather(x, idx, *, axis=0):
    idx = idx.long()
    idx = torch.where(idx < 0, idx + x.shape[axis], idx)
    out = torch.index_select(x, axis, idx.reshape(-1))
    return out.reshape(tuple(x.shape[:axis]) + tuple(idx.shape) + tuple(x.shape[axis + 1:]))


def _scatter_nd(data, indices, updates, *, reduction="none"):
    if reduction not in ("none", b"none"):
        raise NotImplementedError(f"ScatterND reduction {reduction!r}")
    out = data.clone()
    idx = indices.long()
    out[tuple(idx[..., i] for i in range(idx.shape[-1]))] = updates
    return out


def _scatter_elements(data, indices, updates, *, axis=0, reduction="none"):
    idx = indices.long()
    idx = torch.where(idx < 0, idx + data.shape[axis], idx)
    reduction = reduction.decode() if isinstance(reduction, bytes) else reduction
    if reduction == "none":
        return data.clone().scatter_(axis, idx, updates)
    if reduction == "add":
        return data.clone().scatter_add_(axis, idx, updates)
    raise NotImplementedError(f"ScatterElements reduction {reduction!r}")


def _gemm(a, b, c=None, *, alpha=1.0, beta=1.0, transA=0, transB=0):
    y = alpha * ((a.T if transA else a) @ (b.T if transB else b))
    return y + beta * c if c is not None else y


def _layer_norm(x, scale, bias=None, *, axis=-1, epsilon=1e-5, stash_type=1):
    """``(Y, Mean, InvStdDev)``: the gradient graph reads the statistics too."""
    axis = axis % x.dim()
    dims = list(range(axis, x.dim()))
    mean = x.mean(dim=dims, keepdim=True)
    inv_std = torch.rsqrt(((x - mean) ** 2).mean(dim=dims, keepdim=True) + epsilon)
    return F.layer_norm(x, tuple(x.shape[axis:]), scale, bias, epsilon), mean, inv_std


def _constant_of_shape(shape, *, value=None):
    from onnx import numpy_helper
    v = numpy_helper.to_array(value) if value is not None else np.zeros(1, np.float32)
    return torch.full(_ints(shape), torch.as_tensor(v).reshape(-1)[0].item(), dtype=torch.as_tensor(v).dtype)


def _gelu(x, *, approximate="none"):
    approximate = approximate.decode() if isinstance(approximate, bytes) else approximate
    return F.gelu(x, approximate=approximate)


def _unsqueeze(x, axes):
    dims = sorted(a % (x.dim() + len(_ints(axes))) for a in _ints(axes))
    for d in dims:
        x = x.unsqueeze(d)
    return x


#: ONNX op -> torch implementation (inputs positional, attributes as keywords).
OPS = {
    "Add": torch.add, "Sub": torch.sub, "Mul": torch.mul, "Div": torch.div, "MatMul": torch.matmul,
    "Neg": torch.neg, "Exp": torch.exp, "Erf": torch.erf, "Sin": torch.sin, "Cos": torch.cos,
    "Sigmoid": torch.sigmoid, "Tanh": torch.tanh, "Relu": torch.relu, "Gelu": _gelu, "Gemm": _gemm, "LayerNormalization": _layer_norm,
    "Softmax": lambda x, axis=-1: torch.softmax(x, dim=axis),
    "Reshape": _reshape, "Transpose": lambda x, perm=None: x.permute(*(perm or range(x.dim() - 1, -1, -1))),
    "Unsqueeze": _unsqueeze, "Concat": lambda *xs, axis=0: torch.cat(xs, dim=axis), "Slice": _slice,
    "ReduceSum": lambda x, axes=None, **kw: _reduce(torch.sum, x, axes, **kw),
    "ReduceMean": lambda x, axes=None, **kw: _reduce(torch.mean, x, axes, **kw),
    "Gather": _gather, "ScatterND": _scatter_nd, "ScatterElements": _scatter_elements,
    "ConstantOfShape": _constant_of_shape,
    "Expand": lambda x, shape: x * torch.ones(_ints(shape), dtype=x.dtype),
}


class OnnxModule(torch.nn.Module):
    """An ONNX graph evaluated node by node with torch ops (see the module docstring)."""

    def __init__(self, path: str | Path):
        super().__init__()
        import onnx
        from onnx import numpy_helper

        model = onnx.load(str(path))
        self.path = Path(path)
        graph = model.graph
        self.input_names = [i.name for i in graph.input]
        self.output_names = [o.name for o in graph.output]
        self.constants = {t.name: torch.from_numpy(np.array(numpy_helper.to_array(t))) for t in graph.initializer}
        self.nodes = []
        for node in graph.node:
            if (node.op_type not in OPS and node.op_type != "Split") or node.domain not in ("", "ai.onnx"):
                raise NotImplementedError(f"{self.path.name}: ONNX op {node.domain or 'ai.onnx'}.{node.op_type} "
                                          f"is not supported by models.eval.onnx_torch")
            self.nodes.append((node.op_type, list(node.input), list(node.output), _attrs(node)))

    def run(self, *inputs: torch.Tensor) -> list[torch.Tensor]:
        values = dict(self.constants)
        values.update(zip(self.input_names, inputs))
        for op, ins, outs, attrs in self.nodes:
            args = [values[n] if n else None for n in ins]
            while args and args[-1] is None:
                args.pop()
            if op == "Split":
                result = _split(*args, axis=attrs.get("axis", 0), num_outputs=attrs.get("num_outputs"),
                                n_out=len(outs))
            else:
                result = OPS[op](*args, **attrs)
            if isinstance(result, (tuple, list)):
                values.update((n, r) for n, r in zip(outs, result) if n)
            else:
                values[outs[0]] = result
        return [values[n] for n in self.output_names]

    def forward(self, *inputs):
        out = self.run(*inputs)
        return out[0] if len(out) == 1 else tuple(out)


class _CoordinatorLogit(torch.autograd.Function):
    """``logit(score)`` forward; the graph's ``grad`` as d logit / dx backward (d score / dx divided by
    ``p (1 - p)`` for a graph of the ``"probability"`` convention)."""

    @staticmethod
    def forward(ctx, x, t, graph, gradient):
        with torch.no_grad():
            score, grad = graph.run(x.detach(), t.detach())
        score = score.clamp(1e-7, 1.0 - 1e-7)
        if gradient == "probability":
            grad = grad / (score * (1.0 - score)).reshape((-1,) + (1,) * (grad.dim() - 1))
        ctx.save_for_backward(grad)
        return torch.log(score) - torch.log1p(-score)

    @staticmethod
    def backward(ctx, grad_out):
        (dlogit_dx,) = ctx.saved_tensors
        return grad_out.reshape((-1,) + (1,) * (dlogit_dx.dim() - 1)) * dlogit_dx, None, None, None


class CoordinatorFromOnnx(torch.nn.Module):
    """``module(x (B,16,84), t (B,)) -> logit (B,)``; backward uses the exported gradient graph, whose ``grad`` is
    of ``gradient`` (``"probability"`` or ``"logit"``, the manifest's ``constants.coordinator_gradient``)."""

    def __init__(self, path: str | Path, gradient: str = "probability"):
        super().__init__()
        from motionrefit_addon.core.weights import COORDINATOR_GRADIENTS

        if gradient not in COORDINATOR_GRADIENTS:
            raise ValueError(f"coordinator gradient convention must be one of {COORDINATOR_GRADIENTS}, got {gradient!r}")
        self.graph = OnnxModule(path)
        self.gradient = gradient

    def forward(self, x, t):
        return _CoordinatorLogit.apply(x, t, self.graph, self.gradient)


def denoiser_from_onnx(path: str | Path, *, check: bool = True) -> OnnxModule:
    """The exported denoiser as a torch module (parity with onnxruntime checked when ``check``)."""
    module = OnnxModule(path)
    if check:
        parity(module, path, batch=1)
    return module


def coordinator_from_onnx(path: str | Path, *, gradient: str = "probability", check: bool = True) -> CoordinatorFromOnnx:
    """The exported coordinator (score + gradient graph, ``grad`` of ``gradient``) as a logit module with autograd."""
    module = CoordinatorFromOnnx(path, gradient)
    if check:
        parity(module.graph, path, batch=1)
    return module


def _example_inputs(session, batch: int, rng: np.random.Generator) -> dict:
    feeds = {}
    for i in session.get_inputs():
        shape = [batch if not isinstance(d, int) else d for d in i.shape]
        if i.name == "t":
            feeds[i.name] = rng.integers(0, 100, size=shape).astype(np.float32)
        elif i.name == "progress":
            feeds[i.name] = rng.uniform(0, 1, size=shape).astype(np.float32)
        else:
            feeds[i.name] = rng.uniform(-1, 1, size=shape).astype(np.float32)
    return feeds


def parity(module: OnnxModule, path: str | Path, *, batch: int = 1, atol: float = 1e-4) -> float:
    """Largest absolute difference between ``module`` and onnxruntime on random inputs; ``ValueError``
    if it exceeds ``atol`` (relative to each output's scale)."""
    from motionrefit_addon.core.weights import open_session

    session = open_session(path, threads=1)
    feeds = _example_inputs(session, batch, np.random.default_rng(0))
    want = session.run(None, feeds)
    with torch.no_grad():
        got = module.run(*[torch.from_numpy(feeds[n]) for n in module.input_names])
    worst = 0.0
    for name, w, g in zip(module.output_names, want, got):
        err = float(np.abs(g.numpy() - w).max()) / max(1.0, float(np.abs(w).max()))
        worst = max(worst, err)
        if not err <= atol:
            raise ValueError(f"{Path(path).name}: torch evaluation of output {name!r} differs from onnxruntime "
                             f"by {err:.3g} (relative), more than {atol:g}")
    return worst
