"""``docs/results.md`` of ``python -m models.eval``: issue 11's "done when" summary first, then the multi-window
tables (root/pose columns), the window-0 tables (the Table 1 protocol), captured walks, left/right, the part
head, settings, ablations and the paper's reference numbers. Everything comes from ``results.json``'s dict,
so :func:`rerender` rebuilds the page without re-running."""
from __future__ import annotations

import json
import math
from pathlib import Path

from . import done_when as D
from .harness import METHOD_TITLES

TASK_TITLES = {"body_part": "Body-part replacement", "style": "Style transfer", "adjust": "Fine-grained adjustment"}
SEQUENCE_COLUMNS = ("FID", "Diversity", "FS", "E2T R@1", "E2T R@2", "E2T R@3", "E2T AvgR", "E2S R@1", "E2S AvgR",
                    "Err cm", "Err root cm", "Err pose cm", "Moved cm", "Moved root cm", "Moved pose cm",
                    "Moved ÷ real")
WALK_COLUMNS = ("Legs cm", "End ÷ source", "End within 15 %", "Wave Hz", "Wave cm", "Wave Hz ÷ captured",
                "Wave cm ÷ captured", "Wave-band cm ÷ captured", "Wave raised %")


def _cell(column: str, mean: float, ci: float) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    if "R@" in column or column in ("Diversity",) or column.endswith("%"):
        return f"{mean:.2f} ± {ci:.2f}" if "R@" in column or column == "Diversity" else f"{mean:.0f} ± {ci:.0f}"
    if column.endswith("cm"):
        return f"{mean:.1f} ± {ci:.1f}"
    if "÷" in column or column.endswith("Hz"):
        return f"{mean:.2f} ± {ci:.2f}"
    return f"{mean:.3f} ± {ci:.3f}"


def rows_table(rows: list[dict], columns=SEQUENCE_COLUMNS) -> str:
    """Markdown table of ``to_jsonable`` rows (``{"method", "status", "metrics": {col: {"mean", "ci95"}}, "seconds"}``)."""
    head = "| Method | " + " | ".join(columns) + " | time |\n|---|" + "---|" * (len(columns) + 1) + "\n"
    lines = []
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {METHOD_TITLES[r['method']]} | " + " | ".join(["–"] * len(columns)) + f" | {r['status']} |")
            continue
        m = r["metrics"]
        cells = [_cell(c, m[c]["mean"], m[c]["ci95"]) if c in m else "–" for c in columns]
        lines.append(f"| {METHOD_TITLES[r['method']]} | " + " | ".join(cells) + f" | {r['seconds']:.0f} s |")
    return head + "\n".join(lines) + "\n"


def _evaluator_section(ev: dict) -> list[str]:
    val = ev.get("validation", {})
    scores = ", ".join(f"{k} {v:.2f}" for k, v in val.items()) if val else "n/a"
    return [
        "## Retrieval evaluator (TMR-style, `models/evaluator.py`)", "",
        "Motion transformer over 16-frame canonical keypoint windows at 10 fps + MLP over the frozen MiniLM",
        "sentence embedding, filtered symmetric InfoNCE (temperature 0.1), trained on the **train split only**",
        "with templated content/style captions (`models/eval/evaluator_training.py`).", "",
        f"* weights: `models/eval/weights/evaluator.pt` ({ev.get('train_clips', '?')} training clips, "
        f"{ev.get('captions', '?')} distinct captions)",
        f"* training: `{ev.get('command', 'python -m models.eval --retrain-evaluator')}` — {ev.get('steps', '?')} steps,"
        f" batch {ev.get('batch', '?')}, seed {ev.get('seed', '?')}, {ev.get('threads', '?')} thread(s),"
        f" **{ev.get('train_seconds', '?')} s**, final loss {ev.get('final_loss', float('nan')):.3f}",
        f"* validation ({ev.get('val_clips', '?')} val clips, galleries of 32): {scores}",
        "  (`m2t`: window -> caption, the caption text counts as the match; `m2m`: a window retrieves another,"
        " non-overlapping window of the same clip)", "",
    ]


def _model_lines(settings: dict) -> list[str]:
    lines = ["Models and sampler settings:", ""]
    for key, title in (("full", "full"), ("no_mcm", "w/o MotionCutMix")):
        model = (settings.get("models") or {}).get(key)
        sampler = (settings.get("sampler") or {}).get(key) or {}
        if not model:
            continue
        where = model.get("weights") or model.get("checkpoint")
        knobs = ", ".join(f"{k} {sampler[k]}" for k in ("steps", "guidance", "coordinator_strength", "coordinator_steps",
                                                         "coordinator_t_max") if sampler.get(k) is not None)
        lines.append(f"* {title}: `{where}` (model_version {model.get('model_version', '-')}, "
                     f"training step {model.get('step', '-')}); {knobs}")
    lines.append(f"* coordinator strength of the full row: {settings.get('coordinator_strength_full')}")
    val = settings.get("coordinator_strength_validation")
    if val:
        lines.append("  (chosen on validation body-part cases, single windows, 1 run, lowest E2T AvgR: "
                     + ", ".join(f"{k}: AvgR {v['E2T AvgR']:.2f} / R@1 {v['E2T R@1']:.1f}" for k, v in val.items()) + ")")
    lines.append("")
    return lines


def _standing_added_rows(added: list[dict]) -> list[tuple[list[str], list[str], str]]:
    """``(rows, tasks, command)`` for each ``--add-rows`` run, in order, keeping only the (row, task) pairs that no
    later run replaced, so the page names the command that made each row it shows (``results.json`` keeps every
    run). Rows of one run that still stand on the same tasks share a line."""
    out, later = [], set()
    for entry in reversed(added):
        by_tasks: dict[tuple, list[str]] = {}
        for row in entry["rows"]:
            tasks = tuple(t for t in entry["tasks"] if (row, t) not in later)
            if tasks:
                by_tasks.setdefault(tasks, []).append(row)
        later.update((r, t) for r in entry["rows"] for t in entry["tasks"])
        out += [(rows, list(tasks), entry["command"]) for tasks, rows in reversed(list(by_tasks.items()))]
    return out[::-1]


def write_results(path: Path, data: dict) -> None:
    """Write ``docs/results.md`` from the run's ``results.json`` dict."""
    s = data.get("settings", {})
    ev = data.get("evaluator") or {}
    issue = data.get("issue11") or {}
    full = (s.get("models") or {}).get("full") or {}
    version = full.get("model_version") or (f"checkpoint step {full['step']}" if full.get("step") else "?")
    windows = s.get("windows")
    frames = s.get("frames")
    split = D.split_of(issue)
    split_name = D.SPLIT_NAMES[split]
    lines = [f"# Results: `python -m models.eval` on the Bandai Namco {split_name} split", ""]
    if split != "test":
        lines += [f"> **{split_name.capitalize()} split**: for choosing a setting, not the reported results"
                  " (those are the test split's).", ""]
    if s.get("label"):
        lines += [f"> **{s['label']}**", ""]
    lines += [f"Full model evaluated: **{version}** (`{full.get('weights') or full.get('checkpoint') or '?'}`). "
              f"{s.get('runs')} runs, {s.get('cases')} {split_name} cases per task, {windows} windows ({frames} frames,"
              f" {frames / 10 if frames else '?'} s at 10 fps) per case. Every number below comes from the run recorded"
              " here (`docs/results.json` holds the raw values, per run).", "",
              "```", s.get("command", "python -m models.eval"), "```", ""]
    for rows, tasks, command in _standing_added_rows(s.get("added_rows") or []):
        lines += [f"Rows {', '.join(rows)} of {', '.join(tasks)} added later, on the same weights"
                  f" and cases: `{command}`.", ""]
    if s.get("partial"):
        lines += ["**Partial run** (cut short or still running): sections without numbers were not reached.", ""]
    if issue:
        lines += ["## Issue 11: done when", "", D.markdown(D.done_when(issue)), ""]
    lines += ["## Commands", "", "```",
              "python -m models.eval                       # the full evaluation (10 runs x 64 cases, 3 windows)",
              "python -m models.eval --quick               # a check in a few minutes (2 runs x 32 cases)",
              "python -m models.eval --weights DIR         # other exported weights (e.g. model v2)",
              "python -m models.eval --add-rows --rows auto   # run rows into these results (same weights and cases)",
              "python -m models.eval --sides-only          # rerun the left/right cases into these results",
              "python -m models.eval --retrain-evaluator --evaluator-only   # retrain the frozen evaluator (deterministic)",
              "```", ""]
    lines += _evaluator_section(ev)
    seq = issue.get("sequence") or {}
    if seq:
        lines += [f"## Multi-window cases (mean ± 95% CI over {s.get('runs')} runs, {s.get('cases')} cases per task,"
                  f" {windows} windows = {frames} frames each)", "",
                  f"Cases: sequence triplets (`TripletSampler(split=\"{split}\", length={frames})`, one task's generator,"
                  " held-out takes and phrasings); the target starts from the source's first two frames and ramps the"
                  " edit in over 2-6 frames (`source_context_prob = 1`), as the add-on's first window must. Each edit"
                  " runs the add-on's sampler over the whole sequence, so later windows continue from the model's own"
                  " frames (seed = 1000 run + case).", "",
                  "Columns: retrieval, FID and diversity on the evaluator latent averaged over the case's windows"
                  " (each window canonical in its first frame); FS = DIMOS foot score over all frames (h = 1/10 s);"
                  " distances over all frames in the case's frame (its first frame canonical): **Err** = edit to"
                  " target, **Moved** = edit from source, each for all 28 keypoints, the **root** (the pelvis's path)"
                  " and the **pose** (the 27 other keypoints relative to the pelvis); **Moved ÷ real** = Moved over"
                  " the real data's Moved (how far the targets are from their sources; > 1: the edit overshoots).", "",
                  "Rows: *Real data* = the targets; *MDM-BP-style inpainting* = the same denoiser and sampler with every"
                  " step's x0 overwritten by the source outside the ground-truth body-part mask (per window, in each"
                  " window's own frame; no coordinator); *full* = the model as shipped (its coordinator strength),"
                  " alone: nothing held; *Affect = Auto* = the full row with the parts the add-on's default Affect ="
                  " Auto holds for the case's instruction (the weights' part head, else the word rule) held to the"
                  " source at every step, as `Editor.edit` does.", ""]
        for task, t in seq.items():
            if not t.get("rows"):
                continue
            lines += [f"### {TASK_TITLES.get(task, task)}", "", rows_table(t["rows"]), ""]
            freed = next((r["settings"].get("auto_freed") for r in t["rows"]
                          if r["method"] == "auto" and r["status"] == "ok" and r.get("settings")), None)
            if freed:
                n = sum(freed.values())
                lines += ["Affect = Auto freed (cases of " f"{n}): " + "; ".join(f"{k} {v}" for k, v in freed.items())
                          + ".", ""]
            if task == "adjust":
                kr = t.get("keeps_root_cases")
                drift = [r for r in t["rows"] if r["status"] == "ok" and "Root drift cm" in r["metrics"]]
                cells = ", ".join(f"{METHOD_TITLES[r['method']]} {_cell('cm', r['metrics']['Root drift cm']['mean'], r['metrics']['Root drift cm']['ci95'])} cm"
                                  for r in drift)
                lines += [f"Root drift on the {kr} adjustment cases whose target keeps the root (target pelvis < 1 cm"
                          f" from the source's, mean over frames): mean pelvis distance of the edit from the source: {cells}.", ""]
    w0 = issue.get("window0") or {}
    if w0:
        lines += ["## Window 0 only (the Table 1 protocol)", "",
                  "The first 16 frames (1.6 s) of the same edits and cases: window 0 of a multi-window edit *is* a"
                  " single-window edit (same seed, same source frames), so this is Table 1's single-window protocol"
                  " on these cases. The cases are new (sequence triplets whose edit ramps in from the source's"
                  " context), so the numbers are not those of earlier single-window tables.", ""]
        for task, t in w0.items():
            if t.get("rows"):
                lines += [f"### {TASK_TITLES.get(task, task)} (window 0)", "", rows_table(t["rows"]), ""]
    walks = issue.get("walks") or {}
    if walks.get("runs"):
        from .metrics import mean_ci95
        ref = walks["reference"]
        def walk_cells(runs):
            return [_cell(c, *mean_ci95([r[c] for r in runs])) if all(r.get(c) is not None for r in runs)
                    else "–" for c in WALK_COLUMNS]

        table = [("model alone (Affect = Whole body)", walks["runs"])]
        if walks.get("auto_runs"):
            table.append(("Affect = Auto (the product default)", walks["auto_runs"]))
        lines += ["## Captured walks, default settings (Keep Root Path off)", "",
                  f"The {split_name} split's captured normal walks ({', '.join(f'`{c}`' for c in walks['clips'])}), whole clips at"
                  f" 30 fps, each edited with {', '.join(repr(t) for t in walks['instructions'])} exactly as the add-on's"
                  " `Editor.edit` does with its defaults (weights' sampler settings, Keep Root Path off, foot cleanup on,"
                  " detail restoration and rotation fit) except Affect: the first row holds nothing (the model alone),"
                  " the Affect = Auto row holds what Auto locks, as the add-on does by default; measured on the edited"
                  " clip's keypoints at 30 fps. Per run:"
                  " medians over the edits; mean ± 95% CI over runs.", "",
                  "* **Legs cm**: mean world-space distance of the leg keypoints (hips, knees, ankles, feet) from the"
                  " source's; **End ÷ source**: the pelvis's end distance from its start, edit ÷ source (share of edits"
                  " within 15 %);",
                  "* **Wave** (the two wave instructions, the named wrist): side-to-side swing of the wrist about its"
                  " shoulder in the body's heading, over the longest stretch with the wrist raised (else the whole"
                  " clip; *raised %* says how often it was raised): **Hz** = spectral peak in 0.5-4 Hz, **cm** ="
                  " √2 × RMS of the 0.5-4 Hz band (the half-swing of the equivalent sinusoid), **wave-band cm** = the"
                  " same of the band within 30 % of the captured waves' frequency only (the swing at a wave's own"
                  " frequency; slow sway left out); ÷ captured = ratio to"
                  f" the corpus's own captured normal waves of that hand: left {ref['left']['frequency_hz']:.2f} Hz /"
                  f" {ref['left']['amplitude_cm']:.1f} cm ({ref['left']['clips']} clips), right"
                  f" {ref['right']['frequency_hz']:.2f} Hz / {ref['right']['amplitude_cm']:.1f} cm"
                  f" ({ref['right']['clips']} clips), medians over every split.", "",
                  "| row | " + " | ".join(WALK_COLUMNS) + " |", "|" + "---|" * (len(WALK_COLUMNS) + 1)]
        lines += ["| " + " | ".join([label] + walk_cells(runs)) + " |" for label, runs in table]
        lines += [f"({walks.get('seconds', 0):.0f} s.)", ""]
        if walks.get("auto_parts"):
            lines += ["Affect = Auto freed: " + "; ".join(f"{t!r} → {', '.join(p)}" for t, p in walks["auto_parts"].items())
                      + " (every other part held to the source, while sampling and at full rate).", ""]
    sides = issue.get("sides") or {}
    if sides.get("edits"):
        from .metrics import mean_ci95
        m, ci = mean_ci95(sides["edits"])
        lines += ["## Left/right", "",
                  f"{sides['cases']} held-out body-part cases ({sides['left']} left, {sides['right']} right;"
                  f" {sides.get('windows')} windows) whose target content moves one arm (wave/raise one hand, bye,"
                  " guide, respond) and whose instruction names that side and no other. A case is right when the named"
                  " side's arm (elbow, wrist and knuckles relative to its shoulder, in the body's heading) changes more"
                  f" than the other arm: **edits {m:.1f} ± {ci:.1f} %** over runs"
                  + (f" (± {sides['case_ci95']:.1f} over the cases)" if sides.get("case_ci95") is not None else "")
                  + f", targets {sides['real']:.1f} % ({sides.get('seconds', 0):.0f} s)."
                  + (f" Rerun on its own: `{sides['command']}`." if sides.get("command") else ""), ""]
    ph = issue.get("part_head") or {}
    if ph:
        lines += ["## Part head", ""]
        if ph.get("status") == "ok":
            acc = ph["accuracy"]
            lines += [f"`{ph['file']}` on {ph['cases']} {split_name}-split triplets (the training mix of kinds, held-out"
                      " phrasings), threshold 0.5: exact (all five parts right) "
                      f"**{acc['exact']:.1f} %**, per part {acc['mean']:.1f} % ("
                      + ", ".join(f"{k} {acc[k]:.1f} %" for k in ph["label_rate"]) + "); exact by kind: "
                      + ", ".join(f"{k} {v:.1f} %" for k, v in ph["by_kind"].items()) + "; share of labels set: "
                      + ", ".join(f"{k} {v:.0f} %" for k, v in ph["label_rate"].items()) + ".", ""]
        else:
            lines += [f"{ph['status']}.", ""]
    if s.get("models"):
        lines += _model_lines(s)
    abl = data.get("ablations")
    if abl:
        lines += ["## Sampler ablations (window 0 of the body-part cases)", "",
                  "![coordinator strength](figures/ablation_coordinator_strength.png)", "",
                  "![sampling steps](figures/ablation_steps.png)", ""]
    if data.get("speed"):
        from .speed import markdown as speed_markdown
        lines += ["## Speed (issue 7): add-on sampler vs the reference-style loop", "", speed_markdown(data["speed"])]
    lines += [
        "## Paper reference (MotionReFit Table 1, body-part replacement on STANCE; TMR evaluator, not comparable in scale)",
        "", "| Method | FID | Diversity | FS | E2T R@1 | E2S AvgR |", "|---|---|---|---|---|---|",
        "| MDM-BP | 0.44 | 36.71 | 0.91 | 39.05 | |", "| Ours w/o MCM | 0.23 | 36.34 | 0.96 | 51.18 | 1.27 |",
        "| Ours w/o coordinator | 0.23 | 36.18 | 0.97 | 60.78 | 7.54 |",
        "| Ours full | 0.20 | 36.01 | 0.97 | 61.37 | 7.46 (real 8.28) |", "",
        "Our evaluator, data (Bandai Namco, 16-frame windows) and latent size differ, so only the ordering of rows"
        " and the distance to our own real-data row are meaningful, not the absolute values.", "",
        "## Not run", "",
        "* MotionCutMix ratio vs AvgR and window size vs AvgR (paper Fig. 6): each point needs its own training run.",
    ]
    if not s.get("all_rows"):
        lines.append("* The *w/o MotionCutMix* row and the style task's inpainting row (`--all-rows`): not part of"
                     " issue 11's targets, left out to keep the run short.")
    lines.append("")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(lines))


def rerender(json_path: Path, md_path: Path, speed: dict | None = None) -> None:
    """Rebuild ``results.md`` from ``results.json`` (optionally with a new speed section) without re-running."""
    data = json.loads(Path(json_path).read_text())
    if speed is not None:
        data["speed"] = speed
        Path(json_path).write_text(json.dumps(data, indent=1))
    write_results(md_path, data)
