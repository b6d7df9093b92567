"""Table 1 on our data: test sets, methods, generation through the shipped sampler, scoring.

Methods (rows)
--------------
``real``      the test targets themselves (E2T against themselves, E2S = targets vs sources);
``mdm_bp``    MDM-BP-style inpainting baseline: the *shipped denoiser* run through the shipped sampler,
              but every step's x0 prediction is overwritten with the source on the keypoints outside the
              ground-truth body-part mask (MDM's inpainting rule: the add-on's body-part hold,
              :func:`motionrefit_addon.core.affect.hold_denoise_fn`), no coordinator. Only tasks whose test
              cases carry a body-part mask get this row;
``no_mcm``    ours trained on fixed (un-mixed) pairs only: needs the ``no_mcm`` checkpoint;
``no_coord``  ours with ``coordinator_strength = 0``;
``full``      ours with the coordinator at its shipped strength;
``auto``      the full row with the add-on's default **Affect = Auto**: the parts Auto holds for the case's
              instruction (the weights' part head, else the word rule) are the source at every step, as
              ``Editor.edit`` holds them (:func:`motionrefit_addon.core.affect.hold_denoise_fn`). ``full`` is the
              model alone; this row is what an animator gets by default.

Every generated row runs :func:`motionrefit_addon.core.sampler.edit_keypoints` (the add-on's loop) on the
test case's original window, many cases in lock-step (:mod:`.lockstep`) so a denoising step is one
batched network call, with one :class:`~motionrefit_addon.core.settings.EditSettings` per row (the model's
defaults plus the row's overrides, :func:`row_settings`). Run ``r`` uses seed ``1000 * r + case``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from motionrefit_addon.core.affect import hold_coordinator_grad_fn, hold_denoise_fn
from motionrefit_addon.core.axes import MODEL_FPS
from motionrefit_addon.core.canonical import canonicalize
from motionrefit_addon.core.diffusion import NoiseSchedule
from motionrefit_addon.core.normalize import Normalizer
from motionrefit_addon.core.sampler import edit_keypoints
from motionrefit_addon.core.schedulers import Scheduler
from motionrefit_addon.core.settings import EditSettings
from motionrefit_addon.core.skeleton import KEYPOINT_PARENTS, NUM_KEYPOINTS
from motionrefit_addon.core.weights import LEGACY_COORDINATOR_GRADIENT

from . import metrics as M
from .lockstep import run_lockstep

METHODS = ("real", "mdm_bp", "no_mcm", "no_coord", "full", "auto")
METHOD_TITLES = {
    "real": "Real data (targets)",
    "mdm_bp": "MDM-BP-style inpainting (shipped denoiser, GT mask)",
    "no_mcm": "Ours w/o MotionCutMix",
    "no_coord": "Ours w/o coordinator",
    "full": "Ours (full)",
    "auto": "Ours, Affect = Auto (the add-on's default)",
}


@dataclass
class TestSet:
    """Fixed test cases of one task. Keypoint windows ``(n, 16, 28, 3)`` metres, Y-up, each canonical in
    its own first frame; ``text_emb (n, 384)``; ``regen_keypoints (n, 28)`` bool or ``None``: the keypoints
    the edit may change (from the ground-truth body-part mask), used by the MDM-BP row."""

    task: str
    original: np.ndarray
    target: np.ndarray
    instruction: list[str]
    text_emb: np.ndarray
    regen_keypoints: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.original)


@dataclass
class Networks:
    """A trained model as the sampler's batched numpy functions plus its default settings.

    ``settings``: the model's own defaults (its manifest's or training config's ``sampler_defaults``);
    ``coordinator_gradient``: what ``coordinator_grad_fn``'s gradient is of, and so the sampler's guidance rule
    (the manifest's ``constants.coordinator_gradient``);
    ``provenance``: where it came from (``weights`` or ``checkpoint``, ``model_version``, ``step``,
    ``fixed_pairs_only``) for the report."""

    label: str
    denoise_fn: Callable
    coordinator_grad_fn: Callable | None
    normalizer: Normalizer
    scheduler: Scheduler
    prediction: str
    settings: EditSettings = field(default_factory=EditSettings)
    provenance: dict = field(default_factory=dict)
    coordinator_gradient: str = LEGACY_COORDINATOR_GRADIENT

    @property
    def schedule(self) -> NoiseSchedule:
        return self.scheduler.schedule


@dataclass
class RowResult:
    """One row of a task's table: ``status`` ``"ok"`` / ``"not trained"`` / ``"n/a: ..."``,
    ``summary`` metric -> (mean, ci), the seconds it took and the settings it ran with."""

    method: str
    status: str
    summary: dict | None = None
    seconds: float = 0.0
    settings: dict | None = None

    @classmethod
    def from_json(cls, d: dict) -> "RowResult":
        """A row from its ``results.json`` form (:func:`models.eval.pipeline.to_jsonable`)."""
        summary = {k: (v["mean"], v["ci95"]) for k, v in d.get("metrics", {}).items()} or None
        return cls(d["method"], d["status"], summary, d.get("seconds", 0.0), d.get("settings"))


def row_settings(nets: Networks, **overrides) -> EditSettings:
    """The model's default settings with ``overrides`` (field names; ``None`` = the default)."""
    return nets.settings.replace(**{k: v for k, v in overrides.items() if v is not None})


def keypoints_moved_by(joints_mask: np.ndarray, soft_mask: np.ndarray | None = None) -> np.ndarray:
    """Body-part joint masks ``(..., 22)`` -> the ``(..., 28)`` keypoints an MDM-style position-space mask frees.

    ``joints_mask``: joints whose rotation the edit takes from the target (the *hard* set): their own keypoint
    and every keypoint below them in the tree are freed; a masked pelvis frees the pelvis keypoint only
    (otherwise a lower-body mask would free the whole body). ``soft_mask``: boundary joints that are only
    partly blended (e.g. spine1 for a lower-body mask): their own keypoint is freed, not their descendants."""
    jm = np.asarray(joints_mask, dtype=bool)
    out = np.zeros(jm.shape[:-1] + (NUM_KEYPOINTS,), dtype=bool)
    for k in range(NUM_KEYPOINTS):
        chain = []
        j = k
        while j >= 0:
            chain.append(j)
            j = KEYPOINT_PARENTS[j]
        hits = np.zeros(jm.shape[:-1], dtype=bool)
        for a in chain:
            if a < jm.shape[-1] and (a != 0 or k == 0):
                hits |= jm[..., a]
        out[..., k] = hits
    if soft_mask is not None:
        sm = np.asarray(soft_mask, dtype=bool)
        out[..., :sm.shape[-1]] |= sm
    return out


def generate(nets: Networks, test: TestSet, *, run: int, settings: EditSettings,
             inpaint: bool = False, hold: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Edit every test case once with ``settings`` (case ``i`` with seed ``1000 * run + i``); returns
    ``(edited (n, 16, 28, 3) canonical windows, batched calls)``. ``inpaint``: hold every keypoint outside the
    case's ground-truth body-part mask (the MDM-BP row); ``hold (n, 28)`` bool: hold these keypoints of each
    case instead (the Affect = Auto row). A held keypoint is the source in every step's x0 prediction."""
    if inpaint and test.regen_keypoints is None:
        raise ValueError(f"task {test.task!r} has no body-part masks: the inpainting baseline needs them")
    if inpaint and hold is not None:
        raise ValueError("inpaint holds the ground-truth mask's complement: give inpaint or hold, not both")
    if inpaint:
        hold = ~np.asarray(test.regen_keypoints, dtype=bool)
    if hold is not None:
        hold = np.asarray(hold, dtype=bool)
        if hold.shape != (len(test), NUM_KEYPOINTS):
            raise ValueError(f"hold must be ({len(test)}, {NUM_KEYPOINTS}) bool, got {hold.shape}")
    guided = bool(settings.coordinator_strength) and nets.coordinator_grad_fn is not None
    if not guided:
        settings = settings.replace(coordinator_strength=0.0)

    def job(i):
        def go(get):
            dfn = get("denoise")
            cfn = get("coord") if guided else None
            if hold is not None and hold[i].any():
                dfn = hold_denoise_fn(dfn, hold[i], nets.schedule, nets.prediction)
                cfn = hold_coordinator_grad_fn(cfn, hold[i]) if cfn is not None else None
            out = edit_keypoints(test.original[i], test.text_emb[i], dfn, cfn, nets.normalizer,
                                 settings.replace(seed=1000 * run + i), scheduler=nets.scheduler,
                                 prediction=nets.prediction, coordinator_gradient=nets.coordinator_gradient)
            return canonicalize(out)[0]
        return go

    fns = {"denoise": nets.denoise_fn}
    if nets.coordinator_grad_fn is not None:
        fns["coord"] = nets.coordinator_grad_fn
    outs, calls = run_lockstep([job(i) for i in range(len(test))], fns)
    return np.stack(outs).astype(np.float32), calls


def score(evaluator, test: TestSet, edited: np.ndarray, rng: np.random.Generator,
          embeddings: dict | None = None) -> dict[str, float]:
    """Table-1 metrics of one run: E2S / E2T retrieval (galleries of 32), FID (targets vs edited), diversity
    (300 pairs) on evaluator latents, foot score at the model rate (h = 1/10 s), and the mean keypoint
    distance in centimetres to the target (``Err cm``) and from the source (``Moved cm``)."""
    emb = embeddings if embeddings is not None else {}
    if "source" not in emb:
        emb["source"] = evaluator.embed_motions(test.original)
        emb["target"] = evaluator.embed_motions(test.target)
    z_gen = evaluator.embed_motions(edited)
    out = {}
    for k, v in M.batched_retrieval(emb["source"], z_gen, ks=(1, 2, 3)).items():
        out[f"E2S {k}"] = v
    for k, v in M.batched_retrieval(emb["target"], z_gen, ks=(1, 2, 3)).items():
        out[f"E2T {k}"] = v
    out["FID"] = M.frechet_distance(emb["target"], z_gen)
    out["Diversity"] = M.diversity(z_gen, rng)
    out["FS"] = float(np.mean([M.foot_score(w, MODEL_FPS) for w in edited]))
    # in plain units: mean keypoint distance (cm) to the target edit and from the source, same windows
    out["Err cm"] = float(100.0 * np.linalg.norm(edited - test.target, axis=-1).mean())
    out["Moved cm"] = float(100.0 * np.linalg.norm(edited - test.original, axis=-1).mean())
    return out


def summarise(runs: list[dict[str, float]]) -> dict[str, tuple[float, float]]:
    """``{metric: (mean, 95% half-width)}`` over runs."""
    return {k: M.mean_ci95([r[k] for r in runs]) for k in runs[0]}
