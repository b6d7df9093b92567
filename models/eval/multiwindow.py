"""Multi-window test cases (issue 11): Table 1 on sequences of several windows, with the Err and Moved columns
split into root and pose, Moved ÷ real Moved, the root drift of adjustments that keep the root, and the
left/right accuracy of one-sided arm edits.

A case is a *sequence triplet* of ``K`` windows (``TripletSampler(length=16 + 14 (K-1))``, 44 frames = 4.4 s
for K = 3) on the test split with held-out phrasings. Its target starts from the source's first two frames
and ramps the edit in over 2-6 frames (``source_context_prob = 1``), as the add-on's first window does:
window 0 only has the source's frames as context. Every edit runs the add-on's sampler
(:func:`motionrefit_addon.core.sampler.edit_keypoints`) over the whole sequence, so windows 1.. are generated
from the model's own previous frames; many cases run in lock-step (:func:`models.eval.harness.generate`).

Scores per run (seed ``1000 run + case``):

* **sequence** metrics: retrieval, FID and diversity on the mean of the evaluator's latents over the
  ``K`` windows (each canonical in its own first frame, as the evaluator was trained), the foot score over
  all frames, and Err / Moved over all frames in the sequence's frame (first frame canonical), split into
  root and pose (:mod:`models.eval.measures`);
* **window 0** metrics (the first 16 frames of the same edits): the single-window Table 1 protocol. Window 0
  of a K-window edit *is* a single-window edit (the sampler generates it first, from the same seed and the
  same 16 source frames), so this table costs nothing extra.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from motionrefit_addon.core.axes import MODEL_FPS
from motionrefit_addon.core.settings import EditSettings
from motionrefit_addon.core.windows import STRIDE, WINDOW

from . import measures as X
from . import metrics as M
from .harness import Networks, TestSet, generate, row_settings, score, summarise

#: windows per test case (3 windows = 44 frames = 4.4 s at 10 fps)
WINDOWS = 3
SEQUENCE_SEED = 20261215
#: a target "keeps the root" when its pelvis stays this close to the source's (mean over frames, cm)
KEEP_ROOT_CM = 1.0


def sequence_frames(windows: int) -> int:
    """Model-rate frames of ``windows`` windows (16 + 14 per further window)."""
    if windows < 1:
        raise ValueError(f"a case needs at least one window, got {windows}")
    return WINDOW + STRIDE * (windows - 1)


@dataclass
class SequenceSet(TestSet):
    """A :class:`~models.eval.harness.TestSet` of ``(n, F, 28, 3)`` sequences, each canonical in its first
    frame, with the sampler's ``detail`` strings, the part labels ``parts (n, 5)`` and, for left/right cases,
    the side each instruction names."""

    detail: list = field(default_factory=list)
    parts: np.ndarray | None = None
    sides: list | None = None

    @property
    def windows(self) -> int:
        return 1 + (self.original.shape[1] - WINDOW) // STRIDE

    def first_window(self) -> TestSet:
        """The window-0 view: the first 16 frames of every case (already canonical in their first frame)."""
        return TestSet(self.task, self.original[:, :WINDOW], self.target[:, :WINDOW], self.instruction,
                       self.text_emb, self.regen_keypoints)


def _sampler(corpus, masks, split: str, task: str, frames: int, **config):
    from models.data.triplets import TripletConfig, TripletSampler

    cfg = TripletConfig(ratios={task: 1.0}, source_context_prob=1.0, **config)
    return TripletSampler(corpus=corpus, split=split, config=cfg, masks=masks, length=frames)


def _set_from_batch(task: str, b: dict, embed, masks) -> SequenceSet:
    from .pipeline import keypoints_moved_by, regen_joints

    joints = [regen_joints(d.split("|")[0], masks) for d in b["detail"]]
    regen = None
    if all(j is not None for j in joints):
        regen = keypoints_moved_by(np.stack([j[0] for j in joints]), np.stack([j[1] for j in joints]))
    return SequenceSet(task, np.asarray(b["original"], np.float32), np.asarray(b["edited"], np.float32),
                       list(b["instruction"]), np.asarray(embed(list(b["instruction"])), np.float32), regen,
                       detail=list(b["detail"]), parts=np.asarray(b["parts"]))


#: the tasks of the multi-window cases (a task's place here seeds its cases)
SEQUENCE_TASKS = ("body_part", "style", "adjust")


def load_sequence_sets(embed, cases: int, *, windows: int = WINDOWS, seed: int = SEQUENCE_SEED, tasks=None,
                       split: str = "test", corpus=None, masks=None) -> dict[str, SequenceSet]:
    """``cases`` sequence triplets of ``windows`` windows per task (body_part / style / adjust), drawn on
    ``split`` with its held-out phrasings; deterministic for ``seed`` and the task (whichever ``tasks`` are drawn
    together)."""
    from models.data.corpus import Corpus
    from models.data.masks import MaskTable
    from models.data.splits import split_ids

    corpus = corpus if corpus is not None else Corpus.load(split_ids(split))
    masks = masks or MaskTable.load()
    frames = sequence_frames(windows)
    out = {}
    for task in tasks or SEQUENCE_TASKS:
        # a task's cases depend on the task, never on which other tasks are drawn with it
        rng = np.random.default_rng([seed, SEQUENCE_TASKS.index(task)])
        b = _sampler(corpus, masks, split, task, frames).sample(cases, rng)
        out[task] = _set_from_batch(task, b, embed, masks)
    return out


#: the mask parts of one-sided arm contents (wave/raise one hand, bye, guide, respond)
ONE_SIDED = {"left_arm": "left", "right_arm": "right"}


def load_side_set(embed, cases: int, *, windows: int = WINDOWS, seed: int = SEQUENCE_SEED, split: str = "test",
                  corpus=None, masks=None, max_draws: int = 20) -> SequenceSet:
    """Held-out body-part sequence cases whose target content moves one arm (its mask is the left or the right
    arm) and whose instruction names that side and no other (the part is always named, ``name_part_prob``
    1); ``sides[i]`` is the side. Deterministic for ``seed``."""
    from models.data.corpus import Corpus
    from models.data.masks import MaskTable
    from models.data.splits import split_ids

    corpus = corpus if corpus is not None else Corpus.load(split_ids(split))
    masks = masks or MaskTable.load()
    sampler = _sampler(corpus, masks, split, "body_part", sequence_frames(windows), name_part_prob=1.0)
    sampler.annotated = [c for c in sampler.annotated if masks.for_content(c).part in ONE_SIDED]
    if not sampler.annotated:
        raise ValueError(f"split {split!r} has no one-sided arm contents long enough for {windows} windows")
    rng = np.random.default_rng([seed, 99])
    keep: dict[str, list] = {}
    for _ in range(max_draws):
        b = sampler.sample(cases, rng)
        for i, (text, detail) in enumerate(zip(b["instruction"], b["detail"])):
            side = ONE_SIDED[detail.split("|")[0].split(":")[2]]
            if X.named_side(text) == side and len(keep.get("instruction", [])) < cases:
                for key, v in b.items():
                    keep.setdefault(key, []).append(v[i])
                keep.setdefault("side", []).append(side)
        if len(keep.get("instruction", [])) >= cases:
            break
    if len(keep.get("instruction", [])) < cases:
        raise ValueError(f"only {len(keep.get('instruction', []))} of {cases} one-sided cases found")
    batch = {k: (np.stack(v) if isinstance(v[0], np.ndarray) else v) for k, v in keep.items()}
    out = _set_from_batch("body_part", batch, embed, masks)
    out.sides = list(batch["side"])
    return out


# -- scoring -------------------------------------------------------------------------------------------
def window_latents(evaluator, seqs: np.ndarray) -> np.ndarray:
    """Mean evaluator latent over a sequence's windows (window ``k`` = frames ``14k .. 14k+15``, each
    canonical in its own first frame): ``(n, F, 28, 3)`` -> ``(n, latent)``."""
    from models.data.triplets import canonicalize_windows

    seqs = np.asarray(seqs)
    k = 1 + (seqs.shape[1] - WINDOW) // STRIDE
    z = [evaluator.embed_motions(canonicalize_windows(seqs[:, STRIDE * i:STRIDE * i + WINDOW]).astype(np.float32))
         for i in range(k)]
    return np.mean(z, axis=0)


def score_sequences(evaluator, test: SequenceSet, edited: np.ndarray, rng: np.random.Generator,
                    cache: dict | None = None) -> tuple[dict[str, float], dict[str, float]]:
    """``(sequence metrics, window-0 metrics)`` of one run's edits ``(n, F, 28, 3)`` (see the module docstring).
    ``cache`` keeps the source/target latents between runs."""
    cache = cache if cache is not None else {}
    if "source" not in cache:
        cache["source"] = window_latents(evaluator, test.original)
        cache["target"] = window_latents(evaluator, test.target)
        cache["w0"] = {}
        cache["real_moved"] = float(X.keypoint_cm(test.target, test.original).mean())
        cache["real_moved_w0"] = float(X.keypoint_cm(test.target[:, :WINDOW], test.original[:, :WINDOW]).mean())
        cache["keeps_root"] = X.keeps_root(test.original, test.target, KEEP_ROOT_CM)
    edited = np.asarray(edited, np.float64)
    z = window_latents(evaluator, edited)
    seq: dict[str, float] = {}
    for name, ref in (("E2S", cache["source"]), ("E2T", cache["target"])):
        for k, v in M.batched_retrieval(ref, z, ks=(1, 2, 3)).items():
            seq[f"{name} {k}"] = v
    seq["FID"] = M.frechet_distance(cache["target"], z)
    seq["Diversity"] = M.diversity(z, rng)
    seq["FS"] = float(np.mean([M.foot_score(w, MODEL_FPS) for w in edited]))
    seq.update(_distances(edited, test.target, test.original, cache["real_moved"]))
    kr = cache["keeps_root"]
    seq["Root drift cm"] = float(X.root_cm(edited[kr], test.original[kr]).mean()) if kr.any() else float("nan")
    w0 = score(evaluator, test.first_window(), edited[:, :WINDOW].astype(np.float32), rng, cache["w0"])
    w0.update(_distances(edited[:, :WINDOW], test.target[:, :WINDOW], test.original[:, :WINDOW], cache["real_moved_w0"]))
    return seq, w0


def _distances(edited, target, source, real_moved: float) -> dict[str, float]:
    moved = float(X.keypoint_cm(edited, source).mean())
    return {"Err cm": float(X.keypoint_cm(edited, target).mean()),
            "Err root cm": float(X.root_cm(edited, target).mean()),
            "Err pose cm": float(X.pose_cm(edited, target).mean()),
            "Moved cm": moved,
            "Moved root cm": float(X.root_cm(edited, source).mean()),
            "Moved pose cm": float(X.pose_cm(edited, source).mean()),
            "Moved ÷ real": moved / real_moved if real_moved > 0 else float("nan")}


def sampler_settings(net: Networks, steps: int | None = None, guidance: float | None = None,
                     **overrides) -> EditSettings:
    """The settings a row runs with: the weights' own defaults unless given (``None`` = the default)."""
    return row_settings(net, steps=steps, guidance=guidance, **overrides)


@dataclass
class SequenceRows:
    """One task's rows: ``sequence`` and ``window0`` tables (:class:`models.eval.pipeline.RowResult` lists) and
    every run's raw metrics per method (``per_run[method] = [(sequence, window0), ...]``)."""

    sequence: list
    window0: list
    per_run: dict


#: what each generated row holds to the source, as its settings record it (``affect``)
ROW_AFFECT = {"mdm_bp": "ground-truth mask", "no_mcm": "whole_body", "no_coord": "whole_body",
              "full": "whole_body", "auto": "auto"}


def auto_holds(test: SequenceSet, affect) -> tuple[np.ndarray, dict[str, int]]:
    """What Affect = Auto holds on each case: ``(hold (n, 28) bool, {freed parts: cases})``. ``affect``:
    ``instruction -> core.affect.Affect`` (:func:`models.eval.walks.auto_affect`)."""
    from motionrefit_addon.core.affect import describe_parts, held_keypoints

    resolved = {text: affect(text) for text in dict.fromkeys(test.instruction)}
    hold = np.stack([held_keypoints(resolved[text].held) for text in test.instruction])
    freed: dict[str, int] = {}
    for text in test.instruction:
        key = describe_parts(resolved[text].parts)
        freed[key] = freed.get(key, 0) + 1
    return hold, dict(sorted(freed.items(), key=lambda kv: -kv[1]))


def evaluate_sequences(evaluator, test: SequenceSet, nets: dict[str, Networks], *, runs: int,
                       coordinator_strength: float, steps: int | None = None, guidance: float | None = None,
                       methods=("real", "mdm_bp", "full"), affect=None, log=print) -> SequenceRows:
    """The rows ``methods`` (of ``real``, ``mdm_bp``, ``no_mcm``, ``no_coord``, ``full``, ``auto``) of one task
    on multi-window cases. ``no_coord`` is the full model at strength 0: when the full row's strength is 0
    it is the same edits, reported once as ``full``. ``auto`` is the full row with what Affect = Auto holds
    (``affect``: ``instruction -> core.affect.Affect``; without it the row is n/a)."""
    from .pipeline import RowResult

    cache: dict = {}
    seq_rows, w0_rows, per_run = [], [], {}
    for method in methods:
        t0 = time.time()
        if method == "real":
            runs_out = [score_sequences(evaluator, test, test.target, np.random.default_rng(r), cache)
                        for r in range(runs)]
            seconds, settings = time.time() - t0, None
        else:
            net = nets.get("no_mcm" if method == "no_mcm" else "full")
            status = None
            if net is None:
                status = "not trained"
            elif method == "mdm_bp" and test.regen_keypoints is None:
                status = "n/a: no body-part mask for this task"
            elif method == "no_coord" and coordinator_strength == 0.0:
                status = "= full (coordinator strength 0)"
            elif method == "auto" and affect is None:
                status = "n/a: Affect = Auto needs exported weights (their part head)"
            if status is not None:
                seq_rows.append(RowResult(method, status))
                w0_rows.append(RowResult(method, status))
                continue
            row = sampler_settings(net, steps, guidance, coordinator_strength=coordinator_strength
                                   if method in ("full", "auto") else 0.0)
            inpaint = method == "mdm_bp"
            hold, freed = auto_holds(test, affect) if method == "auto" else (None, None)
            runs_out = []
            for r in range(runs):
                edited, _ = generate(net, test, run=r, settings=row, inpaint=inpaint, hold=hold)
                runs_out.append(score_sequences(evaluator, test, edited, np.random.default_rng(r), cache))
            seconds = time.time() - t0
            settings = {**row.as_dict(), "affect": ROW_AFFECT[method], "inpaint": inpaint,
                        "windows": test.windows, "step": net.provenance.get("step")}
            if freed is not None:
                settings["auto_freed"] = freed
        per_run[method] = runs_out
        seq_rows.append(RowResult(method, "ok", summarise([s for s, _ in runs_out]), seconds, settings))
        w0_rows.append(RowResult(method, "ok", summarise([w for _, w in runs_out]), seconds, settings))
        log(f"  {test.task:9s} {method:9s} {seconds:6.1f}s  " + "  ".join(
            f"{k}={seq_rows[-1].summary[k][0]:.2f}" for k in ("E2T R@1", "FS", "Err root cm", "Err pose cm",
                                                              "Moved ÷ real", "Root drift cm")))
    return SequenceRows(seq_rows, w0_rows, per_run)


def evaluate_sides(test: SequenceSet, net: Networks, *, runs: int, coordinator_strength: float,
                   steps: int | None = None, guidance: float | None = None) -> dict:
    """Left/right accuracy on one-sided cases: the share (%) of edits whose named side's arm changes more
    than the other arm (:func:`models.eval.measures.side_correct`), per run, and the same share for the
    targets (the data's own reference). Returns ``{"edits": [per-run %], "real": %, "cases": n,
    "per_case": [each case's % right over the runs], "case_ci95": half-width over the cases, ...}``.

    ``edits``' CI is over runs (seeds) on the same cases; ``case_ci95`` is the 95 % half-width of the mean of
    ``per_case`` over the cases (:func:`~.metrics.mean_ci95`), the uncertainty from which cases were drawn."""
    if not test.sides:
        raise ValueError("the left/right cases need the side each instruction names (load_side_set)")
    real = 100.0 * float(X.side_correct(test.target, test.original, test.sides).mean())
    row = sampler_settings(net, steps, guidance, coordinator_strength=coordinator_strength)
    right, t0 = [], time.time()
    for r in range(runs):
        edited, _ = generate(net, test, run=r, settings=row)
        right.append(X.side_correct(edited, test.original, test.sides))
    right = np.asarray(right, np.float64)                       # (runs, cases)
    per_case = 100.0 * right.mean(axis=0)
    return {"edits": (100.0 * right.mean(axis=1)).tolist(), "real": real, "cases": len(test),
            "left": test.sides.count("left"), "right": test.sides.count("right"),
            "per_case": per_case.tolist(), "case_ci95": M.mean_ci95(per_case)[1],
            "seconds": round(time.time() - t0, 1), "windows": test.windows}
