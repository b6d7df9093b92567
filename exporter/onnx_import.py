"""Exported ONNX weights -> torch state dicts (the inverse of :mod:`exporter.networks`, for warm starts and
for re-exporting a shipped coordinator in another gradient convention: :func:`coordinator_state_from_onnx`).

Training can continue from the shipped weights on a machine that has no training checkpoint: the
denoiser's ONNX graph holds every parameter, some under their ``state_dict`` names and some as the
anonymous, transposed or constant-folded initializers ``torch.onnx.export(dynamo=True)`` makes of them:

* Linear weights used by MatMul appear transposed, in module order;
* ``context_mask * context_flag`` is folded into one ``(16, d)`` constant (row 0 is the flag);
* initializers with equal values are stored once: ``in_original.bias`` is read from ``in_noisy.bias``, and
  ``text_proj.bias`` / ``progress_embed.mlp.2.bias`` from ``t_embed.mlp.2.bias`` (:data:`SHARED`).

:func:`denoiser_state_from_onnx` checks the mapping by running both on random inputs and refuses one whose
outputs differ (a future exporter that lays the graph out differently fails loudly, not silently).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models.networks import CONTEXT, FEATURES, TEXT_DIM, WINDOW, Coordinator, Denoiser, DenoiserConfig

PARITY_TOLERANCE = 1e-4
#: parameters the exported graph reads from another parameter's (deduplicated, equal-valued) initializer
SHARED = {"in_original.bias": "in_noisy.bias", "text_proj.bias": "t_embed.mlp.2.bias",
          "progress_embed.mlp.2.bias": "t_embed.mlp.2.bias"}


def _initializers(path: Path) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    return {i.name: numpy_helper.to_array(i).copy() for i in model.graph.initializer}


def _parity(den: Denoiser, path: Path, seed: int = 0) -> float:
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    b = 3
    feeds = {"x_t": rng.standard_normal((b, WINDOW, FEATURES)).astype(np.float32),
             "original": rng.uniform(-1, 1, (b, WINDOW, FEATURES)).astype(np.float32),
             "t": np.array([0.0, 40.0, 99.0], np.float32),
             "text": rng.standard_normal((b, TEXT_DIM)).astype(np.float32) * 0.05,
             "progress": np.array([0.0, 0.5, 0.9], np.float32)}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    want = sess.run(None, feeds)[0]
    with torch.no_grad():
        got = den(*(torch.from_numpy(feeds[k]) for k in ("x_t", "original", "t", "text", "progress"))).numpy()
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-6))


def infer_config(path: Path | str) -> list[DenoiserConfig]:
    """Candidate configs of an exported denoiser from its parameter shapes (width, depth, MLP ratio) and
    names (adaptive norm: the blocks' ``mod`` Linear, kept under its name); the head count is not stored in
    any weight, so one candidate per divisor of the width."""
    init = _initializers(Path(path))
    if "pos" not in init:
        raise ValueError(f"{path}: no 'pos' initializer; not a MotionReFit denoiser")
    d = int(init["pos"].shape[1])
    layers = sum(1 for k in init if k.startswith("blocks.") and k.endswith(".ln1.weight"))
    ff = int(init["blocks.0.mlp.0.bias"].shape[0]) // d if layers else 4
    adaptive = any(k.startswith("blocks.") and ".mod." in k for k in init)
    return [DenoiserConfig(d_model=d, n_layers=layers, n_heads=h, ff_mult=ff, adaptive_norm=adaptive)
            for h in (4, 8, 2, 1, 16) if d % h == 0]


def denoiser_state_from_onnx(path: Path | str, cfg: DenoiserConfig | None = None) -> dict[str, torch.Tensor]:
    """The ``Denoiser`` state dict that reproduces ``path`` (an exported ``denoiser.onnx``); ``cfg``: its
    architecture (default: inferred, :func:`infer_config`, the head count by parity).

    Raises ``ValueError`` when the graph's parameters cannot be mapped or the rebuilt network's outputs
    differ from onnxruntime's by more than :data:`PARITY_TOLERANCE` (relative)."""
    path = Path(path)
    if cfg is None:
        errors = []
        for candidate in infer_config(path):
            try:
                return denoiser_state_from_onnx(path, candidate)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[-1] if errors else f"{path}: no candidate architecture")
    init = _initializers(path)
    den = Denoiser(cfg).eval()
    sd = {k: v.clone() for k, v in den.state_dict().items()}
    named = [k for k in sd if k in init and tuple(init[k].shape) == tuple(sd[k].shape)]
    for k in named:
        sd[k] = torch.from_numpy(init[k].astype(np.float32))
    anonymous = [k for k in init if k not in sd]
    d = den.cfg.d_model
    # the folded context flag: a (16, d) constant whose first CONTEXT rows are the flag, the rest zero
    flags = [k for k in anonymous if init[k].shape == (WINDOW, d) and np.allclose(init[k][CONTEXT:], 0)]
    if len(flags) == 1:
        sd["context_flag"] = torch.from_numpy(init[flags[0]][0].astype(np.float32))
        anonymous.remove(flags[0])
    # transposed Linear weights, in module order
    pool = [k for k in anonymous if init[k].ndim == 2]
    for k in [k for k in sd if k.endswith(".weight") and k not in named and sd[k].ndim == 2]:
        shape = tuple(sd[k].shape)[::-1]
        match = next((p for p in pool if init[p].shape == shape), None)
        if match is None:
            raise ValueError(f"{path}: no initializer for {k} {tuple(sd[k].shape)}; exported by another version?")
        sd[k] = torch.from_numpy(np.ascontiguousarray(init[match].T).astype(np.float32))
        pool.remove(match)
    for k in sd:
        if k.endswith(".bias") and k not in named:
            if SHARED.get(k) not in named:
                raise ValueError(f"{path}: no initializer for {k}; exported by another version?")
            sd[k] = sd[SHARED[k]].clone()
    den.load_state_dict(sd)
    err = _parity(den, path)
    if err > PARITY_TOLERANCE:
        raise ValueError(f"{path}: rebuilt torch denoiser differs from the ONNX graph by {err:.2e} (relative); "
                         "the exporter's graph layout changed, update exporter/onnx_import.py")
    return sd


def coordinator_state_from_onnx(path: Path | str, template: Coordinator, *,
                                gradient: str = "probability") -> dict[str, torch.Tensor]:
    """The float32 ``Coordinator`` state dict of an exported ``coordinator.onnx`` (score-and-gradient graph).

    The traced graph keeps every parameter as an anonymous initializer (some transposed), so the parameters are
    named by ``template``: a coordinator of the same architecture whose weights equal the graph's to float16
    precision (the compact training state, e.g. ``models/state/v3.pt``, stores them so). Each template tensor
    must match exactly one distinct initializer (as is, or transposed) after rounding to float16. The rebuilt
    network is then checked against onnxruntime: score and gradient (of ``gradient``, the graph's convention)
    within :data:`PARITY_TOLERANCE` relative. Raises ``ValueError`` naming the parameter or the mismatch."""
    from models.networks import coordinator_score_and_grad

    path = Path(path)
    init = {k: v for k, v in _initializers(path).items() if v.dtype == np.float32 and v.ndim >= 1}
    sd = {}
    for name, ref in template.state_dict().items():
        want = ref.detach().cpu().to(torch.float16).numpy()
        found = {}
        for key, value in init.items():
            for cand in (value, value.T if value.ndim == 2 else None):
                if cand is not None and cand.shape == want.shape and np.array_equal(cand.astype(np.float16), want):
                    found.setdefault(cand.tobytes(), cand)
        if len(found) != 1:
            raise ValueError(f"{path}: {'no' if not found else len(found)} initializers match the template's {name} "
                             f"{tuple(want.shape)} to float16 precision; is the template the coordinator this graph "
                             "was exported from?")
        sd[name] = torch.from_numpy(np.ascontiguousarray(next(iter(found.values()))).astype(np.float32))
    coord = Coordinator(template.cfg).eval()
    coord.load_state_dict(sd)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst = 0.0
    for t in (0.0, 8.0, 20.0, 60.0):
        x = rng.uniform(-1, 1, (1, WINDOW, FEATURES)).astype(np.float32)
        tt = np.array([t], np.float32)
        s_want, g_want = sess.run(["score", "grad"], {"x": x, "t": tt})
        s_got, g_got = coordinator_score_and_grad(coord, torch.from_numpy(x), torch.from_numpy(tt), gradient)
        worst = max(worst, float(np.abs(s_got.detach().numpy() - s_want).max()),
                    float(np.abs(g_got.detach().numpy() - g_want).max() / max(np.abs(g_want).max(), 1e-12)))
    if worst > PARITY_TOLERANCE:
        raise ValueError(f"{path}: the rebuilt torch coordinator differs from the ONNX graph by {worst:.2e}; the "
                         f"graph's gradient convention may not be {gradient!r}, or the exporter's layout changed")
    return sd
