"""Issue 11's "Done when" list as a table: each target, the measured value (mean ± 95 % CI over runs) and
pass/fail, from the results ``python -m models.eval`` collects (``results.json``'s ``issue11`` section).
Targets are judged on the model alone (the ``full`` row: nothing held); where the Affect = Auto row (what the
add-on does by default) was measured too, its value is in the note.

A target passes when the **mean** meets it; ``CI crosses`` marks a result whose 95 % interval contains the
threshold (more runs or cases would be needed to call it either way)."""
from __future__ import annotations

import math

import numpy as np

from .metrics import mean_ci95

TASK_TITLES = {"body_part": "body part", "style": "style", "adjust": "adjustment"}

#: the splits ``models.eval --split`` evaluates on, and how a results page names them
SPLIT_NAMES = {"test": "test", "val": "validation"}


def split_of(results: dict) -> str:
    """The split a run's cases came from (``issue11.split``; ``"test"`` for runs from before ``--split``)."""
    return results.get("split") or "test"


def _per_run(results: dict, task: str, method: str, metric: str) -> list[float] | None:
    runs = ((results.get("sequence") or {}).get(task) or {}).get("per_run", {}).get(method)
    if not runs:
        return None
    vals = [r.get(metric) for r in runs]
    return None if any(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals) else vals


def _row(target: str, values, test, fmt: str, note: str = "", threshold=None) -> dict:
    if values is None:
        return {"target": target, "value": "not measured", "mean": None, "ci95": None, "pass": None, "note": note}
    mean, ci = mean_ci95(values)
    passed = bool(test(mean))
    if threshold is not None:
        lo, hi = mean - ci, mean + ci
        crosses = any(lo < t < hi for t in (threshold if isinstance(threshold, tuple) else (threshold,)))
        if crosses:
            note = (note + "; " if note else "") + "CI crosses the target"
    return {"target": target, "value": f"{mean:{fmt}} ± {ci:{fmt.lstrip('+')}}", "mean": mean, "ci95": ci, "pass": passed,
            "note": note}


def done_when(results: dict) -> list[dict]:
    """The rows of the summary table (see the module docstring)."""
    rows = []
    r1 = _per_run(results, "body_part", "full", "E2T R@1")
    rows.append(_row("body part E2T R@1 ≥ 45", r1, lambda m: m >= 45, ".1f", threshold=45))
    mdm = _per_run(results, "body_part", "mdm_bp", "E2T R@1")
    diff = None if (r1 is None or mdm is None) else list(np.subtract(r1, mdm))
    rows.append(_row("body part R@1 ≥ inpainting with the GT mask + 5", diff, lambda m: m >= 5, "+.1f",
                     "difference per run (same seeds)", threshold=5))
    rows.append(_row("style E2T R@1 ≥ 65", _per_run(results, "style", "full", "E2T R@1"), lambda m: m >= 65, ".1f",
                     threshold=65))
    rows.append(_row("adjustment E2T R@1 ≥ 75", _per_run(results, "adjust", "full", "E2T R@1"), lambda m: m >= 75,
                     ".1f", threshold=75))
    for task in ("body_part", "style", "adjust"):
        rows.append(_row(f"{TASK_TITLES[task]} foot score ≥ 0.85", _per_run(results, task, "full", "FS"),
                         lambda m: m >= 0.85, ".3f", threshold=0.85))
    measured = [t for t in TASK_TITLES if _per_run(results, t, "full", "Err cm") is not None]
    err_cols = bool(measured) and all(_per_run(results, t, "full", c) is not None for t in measured
                                      for c in ("Err root cm", "Err pose cm", "Moved root cm", "Moved pose cm"))
    rows.append({"target": "Err and Moved split into root and pose columns", "value": "in the tables below"
                 if err_cols else "missing", "mean": None, "ci95": None, "pass": err_cols, "note": ""})
    kr = ((results.get("sequence") or {}).get("adjust") or {}).get("keeps_root_cases")
    rows.append(_row("adjustments keeping the root: root drift ≤ 5 cm",
                     _per_run(results, "adjust", "full", "Root drift cm"), lambda m: m <= 5, ".1f",
                     _join(f"{kr} cases whose target root moves < 1 cm" if kr is not None else "",
                           _auto_note(results, "adjust", "Root drift cm", ".1f")), threshold=5))
    for task in ("body_part", "style", "adjust"):
        rows.append(_row(f"{TASK_TITLES[task]} Moved ÷ real Moved ≤ 1.3", _per_run(results, task, "full", "Moved ÷ real"),
                         lambda m: m <= 1.3, ".2f", _auto_note(results, task, "Moved ÷ real", ".2f"), threshold=1.3))
    walks = results.get("walks") or {}
    wr = walks.get("runs")
    get = (lambda k: [r[k] for r in wr] if all(k in r for r in wr) else None) if wr else (lambda k: None)
    split = SPLIT_NAMES[split_of(results)]
    n_walk = f"{len(walks.get('clips', []))} {split}-split normal walks × {len(walks.get('instructions', []))} arm instructions"
    auto_walks = walks.get("auto_runs")
    auto_legs = (f"Affect = Auto (the default): {_value([r['Legs cm'] for r in auto_walks], '.1f')}"
                 if auto_walks else "")
    rows.append(_row("captured walks, arm instruction: legs move ≤ 5 cm (median, world)", get("Legs cm"),
                     lambda m: m <= 5, ".1f", _join(n_walk if wr else "", auto_legs), threshold=5))
    rows.append(_row("captured walks: end distance within 15 % of the source's (median ratio)", get("End ÷ source"),
                     lambda m: abs(m - 1) <= 0.15, ".2f", "", threshold=(0.85, 1.15)))
    rows.append(_row("wave frequency within 30 % of captured waves (median ratio)", get("Wave Hz ÷ captured"),
                     lambda m: abs(m - 1) <= 0.3, ".2f", _wave_note(walks, "frequency_hz", "Hz"), threshold=(0.7, 1.3)))
    rows.append(_row("wave amplitude within 30 % of captured waves (median ratio)", get("Wave cm ÷ captured"),
                     lambda m: abs(m - 1) <= 0.3, ".2f", _wave_note(walks, "amplitude_cm", "cm"), threshold=(0.7, 1.3)))
    rows.append(_row("wave amplitude at the captured waves' frequency (± 30 %) within 30 % of theirs (median ratio)",
                     get("Wave-band cm ÷ captured"), lambda m: abs(m - 1) <= 0.3, ".2f",
                     _wave_band_note(walks), threshold=(0.7, 1.3)))
    sides = results.get("sides") or {}
    rows.append(_row("left/right: the named side's arm changes, ≥ 90 % of one-sided body-part cases",
                     sides.get("edits"), lambda m: m >= 90, ".1f",
                     _sides_note(sides), threshold=90))
    ph = results.get("part_head") or {}
    if ph.get("status") == "ok":
        acc = ph["accuracy"]
        rows.append({"target": "part head accuracy (no target set)", "value": f"exact {acc['exact']:.1f} %, "
                     f"per part {acc['mean']:.1f} %", "mean": acc["exact"], "ci95": None, "pass": None,
                     "note": f"{ph['cases']} test triplets"})
    else:
        rows.append({"target": "part head accuracy (no target set)", "value": "–", "mean": None, "ci95": None,
                     "pass": None, "note": ph.get("status", "not run")})
    rows.append({"target": "each change's effect on its own (context fix, root representation), with training "
                 "time, samples and hardware", "value": "–", "mean": None, "ci95": None, "pass": None,
                 "note": "model card (training ablations), not measured by models.eval"})
    return rows


def _value(values, fmt: str) -> str:
    mean, ci = mean_ci95(values)
    return f"{mean:{fmt}} ± {ci:{fmt}}"


def _join(*notes: str) -> str:
    return "; ".join(n for n in notes if n)


def _auto_note(results: dict, task: str, metric: str, fmt: str) -> str:
    """The Affect = Auto row's value of ``metric`` (the add-on's default), for a target measured on the model
    alone; ``""`` when that row was not run."""
    values = _per_run(results, task, "auto", metric)
    return f"Affect = Auto (the default): {_value(values, fmt)}" if values else ""


def _sides_note(sides: dict) -> str:
    if not sides:
        return ""
    over_cases = f"; ± {sides['case_ci95']:.1f} over the cases" if sides.get("case_ci95") is not None else ""
    return f"{sides['cases']} cases{over_cases}; targets {sides['real']:.0f} %"


def _wave_note(walks: dict, key: str, unit: str) -> str:
    ref = walks.get("reference")
    wr = walks.get("runs")
    if not ref or not wr:
        return ""
    got = np.mean([r["Wave Hz" if unit == "Hz" else "Wave cm"] for r in wr])
    return (f"edits {got:.2f} {unit}; captured normal waves {ref['left'][key]:.2f} (left, {ref['left']['clips']} clips)"
            f" / {ref['right'][key]:.2f} {unit} (right, {ref['right']['clips']})")


def _wave_band_note(walks: dict) -> str:
    ref = walks.get("reference") or {}
    if not all("wave_band_cm" in ref.get(side, {}) for side in ("left", "right")):
        return ""
    return "; ".join(f"captured {side} waves {ref[side]['wave_band_cm']:.1f} cm in {ref[side]['wave_band'][0]:.2f}–"
                     f"{ref[side]['wave_band'][1]:.2f} Hz" for side in ("left", "right"))


def markdown(rows: list[dict]) -> str:
    out = ["| target (issue 11, done when) | measured | pass | note |", "|---|---|---|---|"]
    for r in rows:
        mark = "–" if r["pass"] is None else ("**pass**" if r["pass"] else "FAIL")
        out.append(f"| {r['target']} | {r['value']} | {mark} | {r['note']} |")
    return "\n".join(out) + "\n"
