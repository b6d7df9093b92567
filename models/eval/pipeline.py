"""End-to-end evaluation: evaluator (load or retrain), test sets, checkpoints, Table 1, docs.

See :mod:`models.eval.__main__` for the command line. Everything here is deterministic for the seeds
given; torch runs on ``threads`` CPU threads.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from motionrefit_addon.core.schedulers import make_scheduler
from motionrefit_addon.core.settings import EditSettings

from .harness import (METHOD_TITLES, Networks, RowResult, TestSet, generate, keypoints_moved_by,  # noqa: F401
                      row_settings, score, summarise)

REPO = Path(__file__).resolve().parents[2]
EVALUATOR_PATH = Path(__file__).resolve().parent / "weights" / "evaluator.pt"
EVALUATOR_STEPS = 1500
EVALUATOR_SEED = 0
TEST_SEED = 20251214

#: Triplet kinds of ``models.data.triplets.TripletSampler`` -> the paper's task titles.
TASK_TITLES = {
    "body_part": "Body-part replacement",
    "style": "Style transfer",
    "adjust": "Fine-grained adjustment",
}


# -- evaluator -------------------------------------------------------------------------------------------
def evaluator_sources(embed):
    """Train / validation :class:`WindowSource` s from the prepared corpus and the committed splits."""
    from models.data.corpus import Corpus
    from models.data.splits import load_splits

    from .evaluator_training import window_source_from_corpus

    splits = load_splits()
    corpus = Corpus.load()
    ids = set(corpus.ids)
    out = []
    for split in ("train", "val"):
        wanted = [i for i in splits[split] if i in ids]
        idx = np.array([corpus.index(i) for i in wanted], dtype=np.int64)
        out.append(window_source_from_corpus(corpus, idx, embed))
    return out


def load_or_train_evaluator(embed, *, retrain: bool = False, path: Path = EVALUATOR_PATH, threads: int = 2,
                            steps: int = EVALUATOR_STEPS, log=print):
    """The frozen evaluator at ``path``; trained (deterministically) and saved there when missing or ``retrain``."""
    from models.evaluator import RetrievalEvaluator

    from .evaluator_training import train_evaluator

    if path.is_file() and not retrain:
        model, meta = RetrievalEvaluator.load(path)
        return model, meta
    train_src, val_src = evaluator_sources(embed)
    log(f"training the evaluator: {len(train_src.starts)} train clips, {len(val_src.starts)} val clips, "
        f"{steps} steps on {threads} thread(s)")
    model, meta = train_evaluator(train_src, val_src, steps=steps, seed=EVALUATOR_SEED, threads=threads, log=log)
    meta["command"] = "python -m models.eval --retrain-evaluator"
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path, meta)
    log(f"evaluator saved to {path}: {json.dumps(meta.get('validation', {}))}")
    return model, meta


# -- networks --------------------------------------------------------------------------------------------
def load_networks(checkpoint: Path, label: str, threads: int = 2) -> Networks:
    """A ``models.train`` checkpoint (``last.pt``, via ``models.train.load_trained``) as batched numpy
    functions for the sampler."""
    import torch

    from models.networks import GUIDANCE_GRADIENT, numpy_coordinator_grad_fn, numpy_denoise_fn
    from models.train import load_trained

    torch.set_num_threads(threads)
    m = load_trained(checkpoint)
    # the convention its export gets (exporter.networks), so a checkpoint guides as its exported weights would
    coord_fn = numpy_coordinator_grad_fn(m.coordinator, of=GUIDANCE_GRADIENT) if m.coordinator is not None else None
    sampler = dict(m.config.get("sampler", {}))
    settings = EditSettings.from_defaults(sampler | {"coordinator_t_max": m.config["coordinator"].get("t_max")})
    return Networks(label=label, denoise_fn=numpy_denoise_fn(m.denoiser), coordinator_grad_fn=coord_fn,
                    normalizer=m.normalizer, scheduler=make_scheduler(sampler.get("sampler") or "ddim", m.schedule),
                    prediction=m.prediction, settings=settings, coordinator_gradient=GUIDANCE_GRADIENT,
                    provenance={"step": m.step, "checkpoint": str(checkpoint),
                                "fixed_pairs_only": bool(m.config["data"].get("fixed_pairs_only", False))})


SHIPPED_WEIGHTS = REPO / "motionrefit_addon" / "weights"
NO_MCM_WEIGHTS = Path(__file__).resolve().parent / "weights" / "no_mcm"


def load_weights_networks(folder: Path, label: str, threads: int = 2) -> Networks:
    """An exported weights folder (``manifest.json`` + ONNX, as ``python -m exporter`` writes it) as the
    sampler's functions, through the add-on's own :class:`~motionrefit_addon.core.engine.Editor` (the
    text encoder is not needed: the evaluation embeds instructions once, with the shipped encoder)."""
    from motionrefit_addon.core.engine import Editor
    from motionrefit_addon.core.weights import load_manifest

    ed = Editor(load_manifest(folder, required=("denoiser",)), threads=threads, text=False)
    ck = dict(ed.manifest.export.get("checkpoint") or {})
    return Networks(label=label, denoise_fn=ed.denoise_fn,
                    coordinator_grad_fn=ed.coordinator_grad_fn if ed.coordinator is not None else None,
                    normalizer=ed.normalizer, scheduler=ed.scheduler, prediction=ed.prediction,
                    settings=ed.default_settings, coordinator_gradient=ed.coordinator_gradient,
                    provenance={"step": ck.get("step"), "weights": _display(folder), "model_version": ed.model_version,
                                "fixed_pairs_only": bool(ck.get("fixed_pairs_only", False))})


def find_weights(full: Path = SHIPPED_WEIGHTS, no_mcm: Path = NO_MCM_WEIGHTS) -> dict[str, Path]:
    """``{"full": folder, "no_mcm": folder}`` for the exported weights folders that exist."""
    return {k: p for k, p in (("full", full), ("no_mcm", no_mcm)) if (p / "manifest.json").is_file()}


def _display(path: Path) -> str:
    try:
        return Path(path).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def find_checkpoints(folder: Path) -> dict[str, Path]:
    """``{"full": path, "no_mcm": path}`` among ``folder/*/last.pt`` (and ``folder/last.pt``), told apart by the
    checkpoint config's ``data.fixed_pairs_only``; the newest (highest step) of each kind wins."""
    import torch

    found: dict[str, tuple[int, Path]] = {}
    cands = sorted(set(folder.glob("*/last.pt")) | set(folder.glob("last.pt"))) if folder.is_dir() else []
    for p in cands:
        try:
            ck = torch.load(p, map_location="cpu", weights_only=False)
        except Exception as exc:  # a half-written file is reported, not fatal
            print(f"skipping unreadable checkpoint {p}: {exc}")
            continue
        kind = "no_mcm" if ck["config"]["data"].get("fixed_pairs_only") else "full"
        step = int(ck.get("step", 0))
        if kind not in found or step > found[kind][0]:
            found[kind] = (step, p)
    return {k: v[1] for k, v in found.items()}


# -- test sets -------------------------------------------------------------------------------------------
def regen_joints(detail: str, masks) -> tuple[np.ndarray, np.ndarray] | None:
    """``(hard (22,), soft (22,))`` body-joint masks of the part a test triplet's edit changes, from its
    sampler ``detail`` string, or ``None`` when the edit has no body-part mask (fine-grained adjustments).

    ``body_part:<content>:<part>`` -> the target content's mask; ``style:<style>:upper|lower`` -> that
    half's mask; ``style:<style>:whole`` -> every body joint (hard)."""
    fields = detail.split(":")
    if fields[0] == "body_part":
        m = masks.for_content(fields[1])
        return None if m is None else (m.hard, m.soft)
    if fields[0] == "style":
        if fields[2] == "whole":
            return np.ones(22, dtype=bool), np.zeros(22, dtype=bool)
        m = masks.parts[f"{fields[2]}_body"]
        return m.hard, m.soft
    return None


def load_test_sets(embed, cases: int, seed: int = TEST_SEED, tasks=None, split: str = "test") -> dict[str, TestSet]:
    """``cases`` fixed triplets per task, drawn by ``models.data``'s ``TripletSampler`` on ``split`` (the
    **test** split and its test-only phrasings by default; ``"val"`` for choosing sampler settings) with only
    that task's generator enabled; deterministic for ``seed``."""
    from models.data.corpus import Corpus
    from models.data.masks import MaskTable
    from models.data.splits import split_ids
    from models.data.triplets import TripletConfig, TripletSampler

    corpus = Corpus.load(split_ids(split))
    masks = MaskTable.load()
    sets = {}
    for k, task in enumerate(tasks or TASK_TITLES):
        sampler = TripletSampler(corpus=corpus, split=split, config=TripletConfig(ratios={task: 1.0}), masks=masks)
        b = sampler.sample(cases, np.random.default_rng([seed, k]))
        joints = [regen_joints(d, masks) for d in b["detail"]]
        regen = None
        if all(j is not None for j in joints):
            regen = keypoints_moved_by(np.stack([j[0] for j in joints]), np.stack([j[1] for j in joints]))
        sets[task] = TestSet(task, np.asarray(b["original"], np.float32), np.asarray(b["edited"], np.float32),
                             list(b["instruction"]), np.asarray(embed(list(b["instruction"])), np.float32), regen)
    return sets


# -- the table -------------------------------------------------------------------------------------------
def evaluate_task(evaluator, test: TestSet, nets: dict[str, Networks], *, runs: int, log=print,
                  **overrides) -> list[RowResult]:
    """All rows of one task's table. ``overrides``: :class:`EditSettings` fields set on top of each model's
    defaults (``None`` = the default; the inpainting and no-coordinator rows run with strength 0)."""
    emb = {}
    rows = []
    t0 = time.time()
    real = [score(evaluator, test, test.target, np.random.default_rng(r), emb) for r in range(runs)]
    rows.append(RowResult("real", "ok", summarise(real), time.time() - t0))
    full = nets.get("full")
    specs = [
        ("mdm_bp", full, dict(coordinator_strength=0.0), True),
        ("no_mcm", nets.get("no_mcm"), dict(coordinator_strength=0.0), False),
        ("no_coord", full, dict(coordinator_strength=0.0), False),
        ("full", full, {}, False),
    ]
    for method, net, extra, inpaint in specs:
        if net is None:
            rows.append(RowResult(method, "not trained"))
            continue
        if inpaint and test.regen_keypoints is None:
            rows.append(RowResult(method, "n/a: no body-part mask for this task"))
            continue
        if method == "full" and net.coordinator_grad_fn is None:
            rows.append(RowResult(method, "not trained (checkpoint has no coordinator)"))
            continue
        settings = row_settings(net, **(overrides | extra))
        t0 = time.time()
        per_run = []
        for r in range(runs):
            edited, _ = generate(net, test, run=r, settings=settings, inpaint=inpaint)
            per_run.append(score(evaluator, test, edited, np.random.default_rng(r), emb))
        rows.append(RowResult(method, "ok", summarise(per_run), time.time() - t0,
                              {**settings.as_dict(), "inpaint": inpaint, "checkpoint": net.provenance.get("checkpoint"),
                               "step": net.provenance.get("step")}))
        log(f"  {test.task:9s} {method:9s} {time.time() - t0:6.1f}s  "
            + "  ".join(f"{k}={v[0]:.3f}" for k, v in rows[-1].summary.items() if k in ("E2T R@1", "E2S AvgR", "FID", "FS")))
    return rows


COLUMNS = ("FID", "Diversity", "FS", "E2T R@1", "E2T R@2", "E2T R@3", "E2T AvgR", "E2S R@1", "E2S R@2", "E2S R@3",
           "E2S AvgR", "Err cm", "Moved cm")


def markdown_table(rows: list[RowResult]) -> str:
    head = "| Method | " + " | ".join(COLUMNS) + " | time |\n|---|" + "---|" * (len(COLUMNS) + 1) + "\n"
    lines = []
    for r in rows:
        if r.status != "ok":
            lines.append(f"| {METHOD_TITLES[r.method]} | " + " | ".join(["–"] * len(COLUMNS)) + f" | {r.status} |")
            continue
        cells = []
        for c in COLUMNS:
            m, ci = r.summary[c]
            cells.append(f"{m:.2f} ± {ci:.2f}" if ("R@" in c or "Diversity" in c) else
                         f"{m:.1f} ± {ci:.1f}" if c.endswith("cm") else f"{m:.3f} ± {ci:.3f}")
        lines.append(f"| {METHOD_TITLES[r.method]} | " + " | ".join(cells) + f" | {r.seconds:.0f} s |")
    return head + "\n".join(lines) + "\n"


def to_jsonable(rows: list[RowResult]) -> list[dict]:
    return [{"method": r.method, "status": r.status, "seconds": round(r.seconds, 1), "settings": r.settings,
             "metrics": {k: {"mean": v[0], "ci95": v[1]} for k, v in (r.summary or {}).items()}} for r in rows]


#: Coordinator strengths tried when choosing the full row's strength on the validation split.
STRENGTH_GRID = (0.0, 1.0, 4.0, 16.0, 64.0)


def choose_coordinator_strength(evaluator, val: TestSet, nets: Networks, grid=STRENGTH_GRID, log=print) -> tuple[float, dict]:
    """The strength in ``grid`` with the lowest E2T AvgR on *validation* cases (one run; ties -> the smaller
    strength). Returns ``(strength, {strength: scores})``; the test split is never used for this choice."""
    emb: dict = {}
    scores = {}
    for s in grid:
        edited, _ = generate(nets, val, run=0, settings=row_settings(nets, coordinator_strength=s))
        scores[s] = score(evaluator, val, edited, np.random.default_rng(0), emb)
        log(f"  val strength {s:g}: E2T AvgR {scores[s]['E2T AvgR']:.3f}  E2T R@1 {scores[s]['E2T R@1']:.1f}  FID {scores[s]['FID']:.2f}")
    best = min(grid, key=lambda s: (round(scores[s]["E2T AvgR"], 6), s))
    return float(best), {str(k): v for k, v in scores.items()}
