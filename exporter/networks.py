"""Export the denoiser and the coordinator's score-and-gradient graph from a training checkpoint.

Checkpoint (``python -m models.train`` writes ``DIR/last.pt``): a torch dict with ``config``
(sections ``model``, ``coordinator``, ``diffusion``, ``sampler``...), ``denoiser`` /
``coordinator`` state_dicts, ``normalizer`` ``{"lo", "hi"}`` and ``step``.

Graphs (all float32):

* ``denoiser.onnx``: ``x_t, original (B,16,84)``, ``t (B,)`` diffusion step, ``text (B,384)``,
  ``progress (B,)`` -> ``prediction (B,16,84)``; ``B`` dynamic. Exported with
  ``torch.onnx.export(dynamo=True)``.
* ``coordinator.onnx``: ``x (1,16,84)``, ``t (1,)`` -> ``score (1,)`` (natural probability,
  ``sigmoid`` of the logit) and ``grad (1,16,84)`` = d sum(logit)/dx (``gradient="logit"``, the default:
  model v2's guidance rule, :mod:`motionrefit_addon.core.guidance`) or d sum(score)/dx
  (``"probability"``, the first rule); the manifest's ``constants.coordinator_gradient`` records which, and the
  sampler picks its rule by it. ``torch.func.grad`` is traced with ``make_fx`` (real tensors, batch 1: the
  sampler's batch; the add-on loops for more) and the traced GraphModule exported with dynamo
  (``onnx-export-notes.md`` §1). ``values_from``: the coordinator's float32 weights are read back from an
  exported ``coordinator.onnx`` (:func:`exporter.onnx_import.coordinator_state_from_onnx`; the checkpoint, e.g.
  the float16 training state ``models/state/v3.pt``, then only supplies the architecture and names them), so a
  shipped coordinator can be re-exported in the new convention exactly.

* ``part_head.onnx`` (model v2, when the denoiser has a part head): ``text (B,384)`` -> ``parts (B,5)``, the
  probability that the instruction edits each of ``constants.edit_parts`` (left arm, right arm, legs, head
  and torso, root), for the add-on's automatic body-part lock.

Parity (checked before anything is written to the manifest): denoiser max abs difference
<= :data:`DENOISER_ATOL` against torch on random and real-like inputs (noised smooth windows at
every step range, unit text embeddings and the all-zero unconditional text), several batch sizes;
coordinator score max abs <= 1e-5 and gradient (of the convention exported) max abs difference <=
:data:`GRAD_RTOL` times the gradient's largest magnitude, at steps across the range and inside the guided
range (``t <= 20``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from motionrefit_addon.core.diffusion import NoiseSchedule
from motionrefit_addon.core.normalize import Normalizer
from motionrefit_addon.core.schedulers import DEFAULT_SCHEDULER
from motionrefit_addon.core.weights import open_session

from .text_encoder import median_ms, strip_metadata

DENOISER_FILE = "denoiser.onnx"
COORDINATOR_FILE = "coordinator.onnx"
PART_HEAD_FILE = "part_head.onnx"
PART_ATOL = 1e-5
DENOISER_INPUTS = ("x_t", "original", "t", "text", "progress")
DENOISER_ATOL = 1e-4
GRAD_RTOL = 1e-4
SCORE_ATOL = 1e-5
COORDINATOR_BATCH = 1


class CheckpointError(RuntimeError):
    pass


def load_checkpoint(checkpoints: Path | str) -> tuple[dict, Path]:
    """``(checkpoint dict, path)`` from ``DIR/last.pt`` (or a ``.pt`` file given directly)."""
    import torch

    path = Path(checkpoints)
    if path.is_dir():
        path = path / "last.pt"
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}: train one with `python -m models.train --out DIR` "
                              "and pass --checkpoints DIR")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    missing = [k for k in ("config", "denoiser", "coordinator", "normalizer") if k not in ck]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}; expected the format written by models.train.save_checkpoint")
    return ck, path


def build_networks(ck: dict):
    """``(Denoiser, Coordinator)`` in eval mode with the checkpoint's weights."""
    from models.networks import Coordinator, Denoiser, DenoiserConfig
    from models.train import coordinator_config   # drops the training-only keys (enabled, t_max)

    cfg = ck["config"]
    den = Denoiser(DenoiserConfig.from_dict(cfg["model"]))
    den.load_state_dict(ck["denoiser"])
    coord = Coordinator(coordinator_config(cfg))
    coord.load_state_dict(ck["coordinator"])
    return den.eval(), coord.eval()


def _write(model, path: Path, doc: str, check: bool = True) -> None:
    import onnx

    strip_metadata(model)
    model.doc_string = doc
    if check:
        onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model.SerializeToString(deterministic=True))


def _example_denoiser_inputs(batch: int = 2, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 16, 84, generator=g), torch.randn(batch, 16, 84, generator=g),
            torch.rand(batch, generator=g) * 99, torch.randn(batch, 384, generator=g), torch.rand(batch, generator=g))


def export_denoiser(denoiser, path: Path) -> Path:
    """Write ``denoiser`` (eval ``models.networks.Denoiser``) as ``path`` (float32, dynamic batch)."""
    return _export_batched(denoiser.eval(), _example_denoiser_inputs(), list(DENOISER_INPUTS), ["prediction"], path,
                           "MotionReFit denoiser (x_t, original, t, text, progress) -> prediction")


def _export_batched(module, example: tuple, inputs: list[str], outputs: list[str], path: Path, doc: str) -> Path:
    """Export ``module`` with dynamo, every input's and output's first axis a dynamic ``batch``."""
    import torch

    batch = torch.export.Dim("batch")
    program = torch.onnx.export(module, example, None, input_names=inputs, output_names=outputs,
                                dynamic_shapes={name: {0: batch} for name in inputs},
                                dynamo=True, external_data=False, verbose=False)
    model = program.model_proto
    for vi in list(model.graph.input) + list(model.graph.output):
        vi.type.tensor_type.shape.dim[0].dim_param = "batch"
    _write(model, Path(path), doc)
    return Path(path)


def export_coordinator(coordinator, path: Path, gradient: str | None = None) -> Path:
    """Write the coordinator's ``(x, t) -> (score, grad)`` graph (batch 1) as ``path``, ``grad`` of ``gradient``
    (``"logit"`` / ``"probability"``; default :data:`models.networks.GUIDANCE_GRADIENT`)."""
    import torch
    from torch.fx.experimental.proxy_tensor import make_fx

    from models.networks import GUIDANCE_GRADIENT, CoordinatorGuidance

    gradient = gradient or GUIDANCE_GRADIENT
    guidance = CoordinatorGuidance(coordinator.eval(), of=gradient)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(COORDINATOR_BATCH, 16, 84, generator=g)
    t = torch.rand(COORDINATOR_BATCH, generator=g) * 99
    traced = make_fx(guidance, tracing_mode="real")(x, t)

    class TracedGuidance(torch.nn.Module):
        def __init__(self, graph_module):
            super().__init__()
            self.graph_module = graph_module

        def forward(self, x, t):
            return self.graph_module(x, t)

    program = torch.onnx.export(
        TracedGuidance(traced).eval(), (x, t), None, input_names=["x", "t"], output_names=["score", "grad"],
        dynamo=True, external_data=False, verbose=False,
    )
    of = "logit" if gradient == "logit" else "score"
    _write(program.model_proto, Path(path),
           f"MotionReFit coordinator guidance (x, t) -> (score = natural probability, grad = d sum({of})/dx), batch 1")
    return Path(path)


class _PartProbabilities:
    """``text -> sigmoid(part logits)`` of a denoiser with a part head, as a module to export."""

    def __new__(cls, denoiser):
        import torch

        class PartProbabilities(torch.nn.Module):
            def __init__(self, den):
                super().__init__()
                self.den = den

            def forward(self, text):
                return torch.sigmoid(self.den.part_logits(text))

        return PartProbabilities(denoiser).eval()


def export_part_head(denoiser, path: Path) -> Path:
    """Write the part head (``text (B,384) -> parts (B,5)`` probabilities, dynamic batch) as ``path``."""
    import torch

    text = torch.randn(2, 384, generator=torch.Generator().manual_seed(0))
    return _export_batched(_PartProbabilities(denoiser), (text,), ["text"], ["parts"], path,
                           "MotionReFit part head text -> probability that each edit part changes")


def part_head_parity(denoiser, onnx_path: Path) -> NetworkParity:
    import torch

    sess = open_session(onnx_path, threads=1)
    rng = np.random.default_rng(3)
    worst = 0.0
    for b in (1, 4):
        text = rng.standard_normal((b, 384)).astype(np.float32)
        text /= np.linalg.norm(text, axis=1, keepdims=True)
        with torch.no_grad():
            ref = torch.sigmoid(denoiser.part_logits(torch.from_numpy(text))).numpy()
        got = sess.run(["parts"], {"text": text})[0]
        worst = max(worst, float(np.abs(got - ref).max()))
    latency = median_ms(lambda: sess.run(["parts"], {"text": text[:1]}))
    return NetworkParity("part_head", Path(onnx_path).stat().st_size, worst, worst, latency, worst <= PART_ATOL)


# -- parity -----------------------------------------------------------------------------------
def real_like_denoiser_inputs(batch: int, seed: int, schedule: NoiseSchedule, text: np.ndarray | None = None):
    """Inputs like the sampler's: smooth windows in [-1, 1] (x0 and a perturbed original), x_t noised
    at integer steps spread over the schedule with clean context frames, unit-norm text rows (half of
    them zero = unconditional) and progress in [0, 1]. Returns float32 arrays in DENOISER_INPUTS order."""
    rng = np.random.default_rng(seed)
    steps = rng.standard_normal((batch, 16, 84)) * 0.08
    x0 = np.clip(np.tanh(np.cumsum(steps, axis=1) + rng.uniform(-0.6, 0.6, (batch, 1, 84))), -1, 1)
    original = np.clip(x0 + 0.05 * rng.standard_normal((batch, 1, 84)), -1, 1)
    t = np.linspace(0, schedule.num_steps - 1, batch).round().astype(np.int64)
    x_t = schedule.q_sample(x0, t, rng.standard_normal(x0.shape))
    x_t[:, :2] = x0[:, :2]
    if text is None:
        text = rng.standard_normal((batch, 384))
        text /= np.linalg.norm(text, axis=1, keepdims=True)
    text = np.resize(text, (batch, 384)).copy()
    text[1::2] = 0.0
    progress = np.linspace(0, 1, batch)
    return [a.astype(np.float32) for a in (x_t, original, t.astype(np.float64), text, progress)]


@dataclass
class NetworkParity:
    name: str
    bytes: int
    max_abs: float
    rel: float
    latency_ms: float
    ok: bool
    note: str = ""

    def row(self) -> str:
        return (f"{self.name:28s} {self.bytes / 1e6:7.2f} MB  max abs {self.max_abs:.2e}  rel {self.rel:.2e}"
                f"  {self.latency_ms:7.2f} ms  {'PASS' if self.ok else 'FAIL'}  {self.note}")


def denoiser_parity(denoiser, onnx_path: Path, schedule: NoiseSchedule, *, name: str = "denoiser",
                    atol: float = DENOISER_ATOL, text: np.ndarray | None = None) -> NetworkParity:
    """Max abs difference ONNX vs torch over random (batch 1, 2, 5) and real-like (batch 2, 8) inputs;
    latency of one sampler call (batch 2: cond + uncond) on 1 thread."""
    import torch

    sess = open_session(onnx_path, threads=1)
    cases = [[a.numpy() for a in _example_denoiser_inputs(b, seed=10 + b)] for b in (1, 2, 5)]
    cases += [real_like_denoiser_inputs(b, 20 + b, schedule, text) for b in (2, 8)]
    worst, scale = 0.0, 0.0
    with torch.no_grad():
        for arrays in cases:
            ref = denoiser(*[torch.from_numpy(a) for a in arrays]).numpy()
            got = sess.run(["prediction"], dict(zip(DENOISER_INPUTS, arrays)))[0]
            worst = max(worst, float(np.abs(got - ref).max()))
            scale = max(scale, float(np.abs(ref).max()))
    feeds = dict(zip(DENOISER_INPUTS, cases[-2]))
    latency = median_ms(lambda: sess.run(["prediction"], feeds))
    return NetworkParity(name, Path(onnx_path).stat().st_size, worst, worst / max(scale, 1e-12), latency, worst <= atol)


def coordinator_parity(coordinator, onnx_path: Path, schedule: NoiseSchedule, *, name: str = "coordinator",
                       gradient: str | None = None) -> NetworkParity:
    """Score max abs and gradient (of ``gradient``: the convention the graph was exported with, default
    :data:`models.networks.GUIDANCE_GRADIENT`) error relative to the gradient's max magnitude, ONNX vs torch
    autograd, over random and real-like windows at several steps (the guided ones, ``t <= 20``, among them);
    latency of one call."""
    import torch

    from models.networks import GUIDANCE_GRADIENT, coordinator_score_and_grad

    gradient = gradient or GUIDANCE_GRADIENT

    sess = open_session(onnx_path, threads=1)
    rng = np.random.default_rng(5)
    xs = [rng.standard_normal((1, 16, 84)).astype(np.float32) for _ in range(3)]
    xs += [real_like_denoiser_inputs(1, 30 + i, schedule)[1] for i in range(5)]
    ts = [np.array([v], np.float32) for v in (0.0, 10.0, 50.0, 99.0, 0.0, 37.0, 4.0, 12.0)]
    score_err, grad_rel = 0.0, 0.0
    for x, t in zip(xs, ts):
        s_ref, g_ref = coordinator_score_and_grad(coordinator.eval(), torch.from_numpy(x), torch.from_numpy(t),
                                                  gradient)
        s_ref, g_ref = s_ref.detach().numpy(), g_ref.detach().numpy()
        s, g = sess.run(["score", "grad"], {"x": x, "t": t})
        score_err = max(score_err, float(np.abs(s - s_ref).max()))
        grad_rel = max(grad_rel, float(np.abs(g - g_ref).max() / max(np.abs(g_ref).max(), 1e-30)))
    latency = median_ms(lambda: sess.run(["score", "grad"], {"x": xs[0], "t": ts[0]}))
    ok = score_err <= SCORE_ATOL and grad_rel <= GRAD_RTOL
    return NetworkParity(name, Path(onnx_path).stat().st_size, score_err, grad_rel, latency, ok,
                         "max abs = score, rel = grad")


def denoiser_variants(denoiser, work_dir: Path, schedule: NoiseSchedule) -> list[NetworkParity]:
    """fp32 vs weight-only fp16 / int8 (block 32) Linear weights vs full fp16: size, parity, latency."""
    import onnx

    from . import quantize

    work_dir = Path(work_dir)
    base = export_denoiser(denoiser, work_dir / "fp32" / DENOISER_FILE)
    results = [denoiser_parity(denoiser, base, schedule, name="fp32")]
    for name, mode in (("weights-fp16", "fp16"), ("weights-int8-block32", "int8-block")):
        m = onnx.load(str(base))
        quantize.quantize_matmul_weights(m, mode, block_size=32, min_elements=1024)
        path = work_dir / name / DENOISER_FILE
        _write(m, path, "variant")
        results.append(denoiser_parity(denoiser, path, schedule, name=name))
    from onnxruntime.transformers.float16 import convert_float_to_float16

    m16 = convert_float_to_float16(onnx.load(str(base)), keep_io_types=True)
    path = work_dir / "fp16-compute" / DENOISER_FILE
    _write(m16, path, "variant", check=False)  # the converter appends Cast nodes out of order
    results.append(denoiser_parity(denoiser, path, schedule, name="fp16-compute"))
    return results


REPO = Path(__file__).resolve().parents[1]


def _display_path(path: Path) -> str:
    """``path`` relative to the repository when inside it (so the manifest holds no machine paths)."""
    path = Path(path).resolve()
    try:
        return path.relative_to(REPO).as_posix()
    except ValueError:
        return path.as_posix()


def manifest_fields(ck: dict, ck_path: Path) -> dict[str, Any]:
    """``model_version``, ``constants`` (normalizer, diffusion) and ``sampler_defaults`` from a checkpoint."""
    from models.train import model_version_of
    from motionrefit_addon.core.weights import sha256_of

    cfg = ck["config"]
    diffusion = dict(cfg.get("diffusion") or {})
    sampler = dict(cfg.get("sampler") or {})
    # the coordinator was trained at steps t <= coordinator.t_max only: the sampler guides only there
    t_max = (cfg.get("coordinator") or {}).get("t_max")
    coordinator_t_max = {} if t_max is None else {"coordinator_t_max": int(t_max)}
    return {
        "model_version": model_version_of(ck),
        # through Normalizer, the one definition: keeps its kind (layout) along with the ranges
        "constants": {"normalizer": Normalizer.from_dict(ck["normalizer"]).to_dict(),
                      "diffusion": diffusion},
        "sampler_defaults": {k: sampler[k] for k in ("steps", "guidance", "root_guidance", "coordinator_strength",
                                                     "coordinator_steps") if k in sampler} | coordinator_t_max
                            | {"sampler": sampler.get("sampler") or DEFAULT_SCHEDULER},
        "checkpoint": {"path": _display_path(ck_path), "sha256": sha256_of(ck_path), "step": int(ck.get("step", 0)),
                       "fixed_pairs_only": bool((cfg.get("data") or {}).get("fixed_pairs_only", False))},
    }


def coordinator_from_weights(folder: Path, template) -> tuple[Any, dict[str, Any]]:
    """The coordinator of the exported weights ``folder`` (its ``coordinator.onnx`` read back exactly, named by
    ``template``, see :func:`exporter.onnx_import.coordinator_state_from_onnx`) and its provenance for the
    manifest's ``export.coordinator.values_from``."""
    from models.networks import Coordinator
    from motionrefit_addon.core.weights import load_manifest

    from .onnx_import import coordinator_state_from_onnx

    manifest = load_manifest(folder, required=("coordinator",))
    path = manifest.path("coordinator")
    state = coordinator_state_from_onnx(path, template, gradient=manifest.coordinator_gradient)
    coord = Coordinator(template.cfg)
    coord.load_state_dict(state)
    return coord.eval(), {"path": _display_path(path), "sha256": manifest.files["coordinator"].sha256,
                          "gradient": manifest.coordinator_gradient, "model_version": manifest.model_version}


def export_from_checkpoint(checkpoints: Path, out: Path, which: Sequence[str], *, gradient: str | None = None,
                           values_from: Path | None = None) -> bool:
    """Export ``which`` (``denoiser``/``coordinator``) from ``checkpoints`` into ``out``, check parity,
    and update the manifest. Returns False (manifest untouched) if a parity check fails.

    ``gradient``: the coordinator graph's convention (default :data:`models.networks.GUIDANCE_GRADIENT`);
    ``values_from``: a weights folder whose ``coordinator.onnx`` supplies the coordinator's exact float32
    weights (the checkpoint's then only name them and must match it to float16 precision)."""
    from models.networks import GUIDANCE_GRADIENT

    from .manifest import update_manifest

    gradient = gradient or GUIDANCE_GRADIENT
    ck, ck_path = load_checkpoint(checkpoints)
    den, coord = build_networks(ck)
    source = None
    if values_from is not None and "coordinator" in which:
        coord, source = coordinator_from_weights(Path(values_from), coord)
    fields = manifest_fields(ck, ck_path)
    schedule = NoiseSchedule.from_dict({k: v for k, v in fields["constants"]["diffusion"].items() if k != "prediction"})
    out = Path(out)
    roles, info, ok, staged = {}, {}, True, []
    if "denoiser" in which:
        path = export_denoiser(den, out / (DENOISER_FILE + ".new"))
        staged.append(path)
        parity = denoiser_parity(den, path, schedule)
        print(parity.row())
        ok &= parity.ok
        roles["denoiser"] = DENOISER_FILE
        info["denoiser"] = {"variant": "fp32", "max_abs_vs_torch": float(f"{parity.max_abs:.2e}")}
        if den.part_head is not None:
            from motionrefit_addon.core.skeleton import EDIT_PARTS

            path = export_part_head(den, out / (PART_HEAD_FILE + ".new"))
            staged.append(path)
            parity = part_head_parity(den, path)
            print(parity.row())
            ok &= parity.ok
            roles["part_head"] = PART_HEAD_FILE
            info["part_head"] = {"max_abs_vs_torch": float(f"{parity.max_abs:.2e}")}
            fields["constants"]["edit_parts"] = list(EDIT_PARTS)
    if "coordinator" in which:
        path = export_coordinator(coord, out / (COORDINATOR_FILE + ".new"), gradient)
        staged.append(path)
        parity = coordinator_parity(coord, path, schedule, gradient=gradient)
        print(parity.row())
        ok &= parity.ok
        roles["coordinator"] = COORDINATOR_FILE
        fields["constants"]["coordinator_gradient"] = gradient
        info["coordinator"] = {"batch": COORDINATOR_BATCH, "gradient": gradient,
                               "grad_rel_vs_autograd": float(f"{parity.rel:.2e}")}
        if source is not None:
            info["coordinator"]["values_from"] = source
    if not ok:
        for path in staged:
            path.unlink()
        print("network parity FAILED; shipped files and manifest left unchanged")
        return False
    for path in staged:  # only now replace the shipped files
        os.replace(path, path.with_suffix(""))
    new_denoiser = "denoiser" in which
    if new_denoiser or source is None:
        info["checkpoint"] = fields["checkpoint"]
    else:   # the coordinator's weights are the other folder's: the denoiser's provenance stays as it was
        info["coordinator"]["checkpoint"] = fields["checkpoint"]
    update_manifest(out, roles, model_version=fields["model_version"], constants=fields["constants"],
                    sampler_defaults=fields["sampler_defaults"], export_info=info,
                    drop_roles=("part_head",) if new_denoiser and "part_head" not in roles else (),
                    replace_sampler_defaults=new_denoiser)
    print(f"wrote {', '.join(str(out / r) for r in roles.values())} and {out / 'manifest.json'}")
    return True
