"""Arm instructions on captured walks, default settings (issue 11): what a new user sees.

The clips are the test split's captured normal-style walks (Bandai ``walk``, ``walk-turn-left`` and
``walk-turn-right``, ``normal`` style: takes no training saw), whole, at their own 30 fps. Each is edited
with each of :data:`ARM_INSTRUCTIONS` exactly as :meth:`motionrefit_addon.core.engine.Editor.edit` does with
its defaults (Keep Root Path **off**, foot cleanup on, the weights' sampler defaults): keypoints -> 10 fps ->
the add-on's sampler over every window -> :meth:`~motionrefit_addon.core.engine.Editor.reconstruct` (detail
restoration, foot cleanup, rotation fit) -> the edited clip's keypoints at 30 fps. The only difference from
``Editor.edit`` is that the sampling of all edits runs in lock-step (one batched network call per step).

Per run (seed ``1000 run + edit``), medians over the edits:

* **legs cm**: mean world-space distance of the leg keypoints from the source's (:func:`~.measures.legs_moved_cm`);
* **end ÷ source**: the pelvis's end distance from its start, edit ÷ source (:func:`~.measures.end_distance_m`);
* for the waves: the waving wrist's side-to-side **frequency** and **amplitude** (:func:`~.measures.wrist_swing`),
  and each as a ratio to the corpus's own captured waves of that hand (normal style, every split: the
  reference is data, not a model output); and the **wave-band amplitude**: the swing at the captured waves'
  frequency (within 30 % of it, :data:`WAVE_BAND`) only, as a ratio to the captured waves' own. A slow sway of a
  raised arm counts toward the amplitude but not toward the wave-band amplitude, so an edit that sways at the
  wrong frequency cannot pass on amplitude by it.
"""
from __future__ import annotations

import time

import numpy as np

from motionrefit_addon.core.axes import MODEL_FPS

from . import measures as X
from .lockstep import run_lockstep

WALK_CONTENTS = ("walk", "walk-turn-left", "walk-turn-right")
WALK_STYLE = "normal"
#: instruction -> the wrist that should wave (None: an arm instruction that is not a wave)
ARM_INSTRUCTIONS = {
    "wave with the right hand": "right",
    "wave with the left hand": "left",
    "raise your left hand": None,
    "raise your right hand": None,
}
SOURCE_FPS = 30.0
#: the wave band, as factors of the captured waves' frequency: the frequencies the frequency target accepts
WAVE_BAND = (0.7, 1.3)


def wave_band(frequency_hz: float) -> tuple[float, float]:
    """The band (Hz) of :data:`WAVE_BAND` around a captured wave frequency."""
    return (WAVE_BAND[0] * frequency_hz, WAVE_BAND[1] * frequency_hz)


def _clip_from_npz(path, skeleton=None):
    from motionrefit_addon.core.clip import Clip
    from motionrefit_addon.core.skeleton import Skeleton

    with np.load(path) as z:
        sk = skeleton or Skeleton(z["skeleton_offsets"], name="corpus")
        return Clip(SOURCE_FPS, sk, z["rotations_30"], z["root_30"]), z["keypoints_30"].astype(np.float64)


def walk_clips(split: str = "test", corpus_dir=None) -> list[tuple[str, object]]:
    """``[(clip id, Clip at 30 fps)]``: the split's captured normal-style walks, sorted by id."""
    from models.data.corpus import CORPUS_DIR, load_index
    from models.data.labels import ClipLabels
    from models.data.splits import split_ids

    d = corpus_dir or CORPUS_DIR
    index = load_index(d)["clips"]
    out = []
    for cid in sorted(split_ids(split)):
        e = index.get(cid)
        if e is None or e["status"] != "ok":
            continue
        lab = ClipLabels.from_dict(e["labels"])
        if lab.content in WALK_CONTENTS and lab.style == WALK_STYLE:
            out.append((cid, _clip_from_npz(d / f"{cid}.npz")[0]))
    if not out:
        raise ValueError(f"no captured {WALK_STYLE} walks in the {split} split of the prepared corpus at {d}")
    return out


def captured_wave_reference(corpus_dir=None, style: str = WALK_STYLE) -> dict:
    """The wrist swing of the corpus's own captured waves, per hand: every prepared ``wave-<side>-hand`` clip
    of ``style`` (all splits), measured at 30 fps with :func:`~.measures.wrist_swing`. Returns
    ``{side: {"frequency_hz": median, "amplitude_cm": median, "wave_band": (lo, hi) Hz around that median
    (:func:`wave_band`), "wave_band_cm": median swing in it, "clips": n, "per_clip": {...}}}``."""
    from models.data.corpus import CORPUS_DIR, load_index
    from models.data.labels import ClipLabels

    d = corpus_dir or CORPUS_DIR
    index = load_index(d)["clips"]
    out = {}
    for side in ("left", "right"):
        per = {}
        for cid, e in sorted(index.items()):
            lab = ClipLabels.from_dict(e["labels"]) if e.get("status") == "ok" else None
            if lab is None or lab.content != f"wave-{side}-hand" or lab.style != style:
                continue
            with np.load(d / f"{cid}.npz") as z:
                per[cid] = z["keypoints_30"].astype(np.float64)
        if not per:
            raise ValueError(f"no captured {style} wave-{side}-hand clips in the prepared corpus at {d}")
        hz = float(np.median([X.wrist_swing(kp, side, SOURCE_FPS)["frequency_hz"] for kp in per.values()]))
        band = wave_band(hz)
        per = {cid: X.wrist_swing(kp, side, SOURCE_FPS, wave_band=band) for cid, kp in per.items()}
        out[side] = {"frequency_hz": hz,
                     "amplitude_cm": float(np.median([v["amplitude_cm"] for v in per.values()])),
                     "wave_band": band, "wave_band_cm": float(np.median([v["wave_band_cm"] for v in per.values()])),
                     "clips": len(per), "per_clip": per}
    return out


def _model_rate(clip):
    from motionrefit_addon.core.engine import model_rate_length
    from motionrefit_addon.core.fk import keypoints as clip_keypoints
    from motionrefit_addon.core.resample import resample_keypoints

    full = clip_keypoints(clip)
    return full, resample_keypoints(full, clip.fps, MODEL_FPS, length=model_rate_length(clip))


def auto_affect(folder, embed):
    """``instruction -> core.affect.Affect`` as the add-on's Affect = Auto resolves it for the weights in ``folder``:
    their part head when they ship one (:func:`models.eval.part_head.find_part_head`), else the word rule."""
    import json
    from pathlib import Path

    from motionrefit_addon.core.affect import PartHead, resolve_affect
    from motionrefit_addon.core.weights import open_session

    from .part_head import find_part_head

    path = find_part_head(Path(folder))
    head = None
    if path is not None:
        order = (json.loads((Path(folder) / "manifest.json").read_text()).get("constants") or {}).get("edit_parts")
        head = PartHead(open_session(path, threads=1), order, where=str(path))

    def resolve(text: str):
        emb = np.asarray(embed([text]), np.float32)[0] if head is not None else None
        return resolve_affect("auto", text, embedding=emb, part_head=head)

    return resolve


def edit_walks(net, clips, embed, *, run: int, instructions=tuple(ARM_INSTRUCTIONS), affect=None,
               steps: int | None = None, guidance: float | None = None) -> list[dict]:
    """Edit every clip with every instruction once (default settings, see the module docstring). Returns one
    ``{"clip", "instruction", "source" (F,28,3), "edited" (F,28,3), "affect"}`` per edit, world keypoints at
    30 fps. ``affect``: ``instruction -> core.affect.Affect`` (e.g. :func:`auto_affect`): the held parts are held
    while sampling and at full rate, as ``Editor.edit`` does; ``None``: nothing is held (the model alone).
    ``steps``/``guidance``: the sampler's, when not the weights' defaults (``models.eval --steps/--guidance``)."""
    from motionrefit_addon.core.affect import held_keypoints, hold_coordinator_grad_fn, hold_denoise_fn
    from motionrefit_addon.core.engine import Editor
    from motionrefit_addon.core.fk import keypoints as clip_keypoints
    from motionrefit_addon.core.sampler import edit_keypoints

    from .multiwindow import sampler_settings

    settings = sampler_settings(net, steps=steps, guidance=guidance)
    strength = settings.coordinator_strength
    if net.coordinator_grad_fn is None:
        strength = 0.0
        settings = settings.replace(coordinator_strength=0.0)
    prepared = [(cid, clip) + _model_rate(clip) for cid, clip in clips]
    emb = np.asarray(embed(list(instructions)), np.float32)
    affects = {text: affect(text) if affect is not None else None for text in instructions}
    jobs, keys = [], []
    for ci, (cid, clip, full, model_kp) in enumerate(prepared):
        for ti, text in enumerate(instructions):
            i = len(jobs)
            keep = held_keypoints(affects[text].held) if affects[text] is not None else None

            def job(get, model_kp=model_kp, e=emb[ti], seed=1000 * run + i, keep=keep):
                dfn, cfn = get("denoise"), get("coord") if strength else None
                if keep is not None and keep.any():
                    dfn = hold_denoise_fn(dfn, keep, net.schedule, net.prediction)
                    cfn = hold_coordinator_grad_fn(cfn, keep) if cfn is not None else None
                return edit_keypoints(model_kp, e, dfn, cfn,
                                      net.normalizer, settings.replace(seed=seed), scheduler=net.scheduler,
                                      prediction=net.prediction, coordinator_gradient=net.coordinator_gradient)
            jobs.append(job)
            keys.append((ci, text))
    fns = {"denoise": net.denoise_fn}
    if strength:
        fns["coord"] = net.coordinator_grad_fn
    outs, _ = run_lockstep(jobs, fns)
    results = []
    for (ci, text), edited_model in zip(keys, outs):
        cid, clip, full, model_kp = prepared[ci]
        held = affects[text].held if affects[text] is not None else ()
        fitted = Editor.reconstruct(clip, model_kp, edited_model, None, clean_feet=True, full_keypoints=full,
                                    keep_root_path=False, hold=held)
        results.append({"clip": cid, "instruction": text, "source": full, "edited": clip_keypoints(fitted),
                        "affect": list(affects[text].parts) if affects[text] is not None else None})
    return results


def measure_walk_edits(edits: list[dict], reference: dict, fps: float = SOURCE_FPS) -> dict:
    """One run's walk measures (medians over the edits, see the module docstring) and the per-edit values."""
    legs, ends, freq, amp, f_ratio, a_ratio, b_ratio, raised, per = [], [], [], [], [], [], [], [], []
    for e in edits:
        row = {"clip": e["clip"], "instruction": e["instruction"],
               "legs_cm": X.legs_moved_cm(e["edited"], e["source"]),
               "end_ratio": X.end_distance_m(e["edited"]) / max(X.end_distance_m(e["source"]), 1e-6)}
        legs.append(row["legs_cm"])
        ends.append(row["end_ratio"])
        side = ARM_INSTRUCTIONS.get(e["instruction"])
        if side is not None:
            ref = reference[side]
            sw = X.wrist_swing(e["edited"], side, fps, wave_band=tuple(ref["wave_band"]))
            row.update(sw)
            freq.append(sw["frequency_hz"])
            amp.append(sw["amplitude_cm"])
            f_ratio.append(sw["frequency_hz"] / ref["frequency_hz"])
            a_ratio.append(sw["amplitude_cm"] / ref["amplitude_cm"])
            b_ratio.append(sw["wave_band_cm"] / ref["wave_band_cm"])
            raised.append(sw["raised"])
        per.append(row)
    med = lambda v: float(np.median(v)) if v else float("nan")   # noqa: E731
    return {"Legs cm": med(legs), "End ÷ source": med(ends),
            "End within 15 %": 100.0 * float(np.mean(np.abs(np.array(ends) - 1.0) <= 0.15)),
            "Wave Hz": med(freq), "Wave cm": med(amp), "Wave Hz ÷ captured": med(f_ratio),
            "Wave cm ÷ captured": med(a_ratio), "Wave-band cm ÷ captured": med(b_ratio),
            "Wave raised %": 100.0 * float(np.mean(raised)) if raised else float("nan"),
            "edits": per}


def evaluate_walks(net, embed, *, runs: int, split: str = "test", log=print, affect=None,
                   steps: int | None = None, guidance: float | None = None) -> dict:
    """All runs of the walk edits: ``{"runs": [per-run measures], "reference": captured waves, "clips": ids,
    "instructions": [...], "sources": the source walks' own swing, "seconds"}``: the model alone (nothing
    held). With ``affect`` (``instruction -> Affect``, :func:`auto_affect`: the product default, Affect = Auto)
    also ``"auto_runs"`` (the same edits with the parts Auto holds held) and ``"auto_parts"`` (instruction ->
    the free parts)."""
    t0 = time.time()
    clips = walk_clips(split)
    reference = captured_wave_reference()
    out = {"runs": [], "reference": reference, "clips": [c for c, _ in clips], "instructions": list(ARM_INSTRUCTIONS)}
    rows = [("runs", None)] + ([("auto_runs", affect)] if affect is not None else [])
    for key, resolve in rows:
        out[key] = []
        for r in range(runs):
            edits = edit_walks(net, clips, embed, run=r, affect=resolve, steps=steps, guidance=guidance)
            out[key].append(measure_walk_edits(edits, reference))
            m = out[key][-1]
            log(f"  walks {'auto ' if resolve else ''}run {r}: legs {m['Legs cm']:.1f} cm, "
                f"end x{m['End ÷ source']:.2f}, wave {m['Wave Hz']:.2f} Hz / {m['Wave cm']:.1f} cm")
    if affect is not None:
        out["auto_parts"] = {t: list(affect(t).parts) for t in ARM_INSTRUCTIONS}
    out["seconds"] = round(time.time() - t0, 1)
    return out
