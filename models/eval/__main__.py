"""``python -m models.eval``: issue 11's measurements and Table 1 on our test split, written to
``docs/results.md`` and ``docs/results.json`` (``--split val``: the same on the validation split, to choose a
setting without looking at the test split).

    python -m models.eval [--weights motionrefit_addon/weights] [--checkpoints DIR] [--runs 10] [--cases 64]
                          [--windows 3] [--side-cases 128] [--quick] [--all-rows] [--label TEXT] [--threads 2]
                          [--ablations] [--retrain-evaluator] [--evaluator-only]

What it measures (every section in ``docs/results.md``, a "done when" summary table first):

* Table 1 on **multi-window** test cases (:mod:`.multiwindow`: K = 3 windows, 44 frames, the add-on's sampler
  over the whole sequence), with Err and Moved split into root and pose, Moved ÷ real Moved and the root
  drift of adjustments whose target keeps the root; the **window-0** view of the same edits (Table 1's
  single-window protocol) comes with it at no cost;
* **captured walks** with arm instructions at default settings (:mod:`.walks`): legs, end distance, a wave's
  wrist frequency and amplitude against the corpus's own waves;
* **left/right** accuracy on one-sided body-part cases; the **part head**'s accuracy when the weights ship one
  (:mod:`.part_head`).

* on a fresh clone the Bandai Namco corpus is first prepared from ``../shared`` (as ``python -m
  models.data prepare`` does, a few minutes, once);
* the retrieval evaluator is loaded from ``models/eval/weights/evaluator.pt`` (retrained
  deterministically when missing or with ``--retrain-evaluator``);
* by default the model is the exported ONNX weights, run by the add-on's own engine (``--weights``, default
  the shipped ``motionrefit_addon/weights``); ``--all-rows`` adds the "w/o MotionCutMix" row
  (``models/eval/weights/no_mcm``, the same recipe trained with ``data.fixed_pairs_only``) and the style
  task's inpainting row;
* ``--checkpoints DIR``: evaluate ``DIR/*/last.pt`` from ``models.train`` (torch) instead (``--speed`` needs
  it: the reference-style loop runs the torch checkpoint);
* ``--quick``: 2 runs x 32 cases (a check in a few minutes); rows without a model are "not trained".
"""
from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from . import done_when as D
from .measures import keeps_root
from .multiwindow import (KEEP_ROOT_CM, WINDOWS, evaluate_sequences, evaluate_sides, load_sequence_sets,
                          load_side_set, sequence_frames)
from .part_head import evaluate_part_head
from .pipeline import (NO_MCM_WEIGHTS, REPO, SHIPPED_WEIGHTS, choose_coordinator_strength, find_checkpoints,
                       find_weights, load_networks, load_or_train_evaluator, load_test_sets, load_weights_networks,
                       to_jsonable)
from .results_doc import rerender, write_results
from .walks import evaluate_walks

TASKS = ("body_part", "style", "adjust")
GENERATED_ROWS = ("mdm_bp", "no_mcm", "no_coord", "full", "auto")
#: the reported results (test split); other splits are written elsewhere (:func:`check_split_out`)
RESULTS_MD = REPO / "docs" / "results.md"


def task_rows(task: str, rows=None, all_rows: bool = False) -> list[str]:
    """The rows of ``task``'s tables: ``real`` then ``rows`` (in table order) or, by default, the inpainting
    row (body part; every task with ``all_rows``), ``no_mcm`` (``all_rows``), ``no_coord``, ``full`` and
    ``auto``."""
    if rows is None:
        rows = ["no_coord", "full", "auto"]
        if task == "body_part" or all_rows:
            rows.append("mdm_bp")
        if all_rows:
            rows.append("no_mcm")
    return ["real"] + [m for m in GENERATED_ROWS if m in rows]


def check_split_out(split: str, out: Path) -> None:
    """Raise ``ValueError`` when a run on another split than test would write the reported results
    (``docs/results.md``)."""
    if split != "test" and Path(out).resolve() == RESULTS_MD.resolve():
        raise ValueError(f"--split {split} would overwrite the reported (test-split) results in docs/results.md: "
                         "pass another --out")


def _clean(obj):
    """JSON-safe copy: NaN -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS, help="exported full model (ONNX + manifest)")
    ap.add_argument("--no-mcm-weights", type=Path, default=NO_MCM_WEIGHTS,
                    help="exported model trained without MotionCutMix")
    ap.add_argument("--checkpoints", type=Path, default=None,
                    help="evaluate models.train checkpoints DIR/*/last.pt (torch) instead of exported weights")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--cases", type=int, default=64, help="test cases per task (multiple of 32)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=None, help="sampling steps (default: the checkpoint's)")
    ap.add_argument("--guidance", type=float, default=None)
    ap.add_argument("--coordinator-strength", type=float, default=None,
                    help="strength of the 'full' row (default: the checkpoint's sampler value, or, if that is 0, "
                         "the best of a small grid on validation body-part cases)")
    ap.add_argument("--tasks", nargs="*", default=list(TASKS), choices=TASKS)
    ap.add_argument("--split", default="test", choices=list(D.SPLIT_NAMES),
                    help="the split the cases, walks and part-head triplets come from: test (the reported results) "
                         "or val (for choosing a sampler setting or a threshold; never report it as the results)")
    ap.add_argument("--windows", type=int, default=WINDOWS, help="windows per test case (3 = 44 frames)")
    ap.add_argument("--side-cases", type=int, default=128, help="one-sided body-part cases for left/right "
                    "(--quick: at most 32)")
    ap.add_argument("--sides-only", action="store_true",
                    help="only rerun the left/right cases of the exported --weights and replace that section of an "
                         "existing --out results.json/results.md (which must be of the same weights; the sampler "
                         "settings not given are the ones those results used)")
    ap.add_argument("--part-cases", type=int, default=512, help="test triplets for the part head's accuracy")
    ap.add_argument("--quick", action="store_true", help="2 runs x 32 cases, 256 part-head triplets, no "
                    "coordinator-strength search: a check in a few minutes")
    ap.add_argument("--all-rows", action="store_true", help="also the w/o MotionCutMix row and the style task's "
                    "inpainting row")
    ap.add_argument("--rows", nargs="+", default=None, choices=GENERATED_ROWS,
                    help="only these generated rows of the task tables (the real-data row always comes); default: "
                         "the inpainting row (body part), no_coord, full and auto (Affect = Auto, exported weights)")
    ap.add_argument("--add-rows", action="store_true",
                    help="only run the --rows rows of --tasks for the exported --weights and add them to (or replace "
                         "them in) an existing --out results.json/results.md of the same weights, on its cases "
                         "(its --cases, --windows and sampler settings)")
    ap.add_argument("--skip-walks", action="store_true", help="leave out the captured walks")
    ap.add_argument("--skip-sides", action="store_true", help="leave out the left/right cases")
    ap.add_argument("--label", default="", help="a line shown at the top of results.md (e.g. which model this is)")
    ap.add_argument("--ablations", action="store_true", help="also sweep coordinator strength and steps (body-part task)")
    ap.add_argument("--speed", action="store_true", help="also time the add-on sampler vs the reference-style loop")
    ap.add_argument("--speed-only", action="store_true",
                    help="only time the speed comparison and add it to an existing results.json/results.md")
    ap.add_argument("--retrain-evaluator", action="store_true")
    ap.add_argument("--evaluator-only", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS_MD)
    args = ap.parse_args(argv)
    if args.quick:
        args.runs, args.cases, args.part_cases = min(args.runs, 2), 32, min(args.part_cases, 256)
        args.side_cases = min(args.side_cases, 32)
    if args.cases % 32:
        ap.error("--cases must be a multiple of 32 (retrieval galleries hold 32)")
    try:
        check_split_out(args.split, args.out)
    except ValueError as e:
        ap.error(str(e))

    import torch

    torch.set_num_threads(args.threads)
    if args.speed_only:
        from .speed import compare
        ckpts = find_checkpoints(args.checkpoints or REPO / "checkpoints")
        if "full" not in ckpts:
            raise SystemExit(f"no full-model checkpoint under {args.checkpoints or REPO / 'checkpoints'}/*/last.pt "
                             "(the speed comparison runs the torch checkpoint): pass --checkpoints DIR")
        speed = compare(ckpts["full"], threads=args.threads)
        print(json.dumps(speed))
        rerender(args.out.with_suffix(".json"), args.out, speed)
        return 0
    from models.text_cache import InstructionEmbeddings

    from models.data.corpus import CORPUS_DIR, INDEX_NAME, Corpus, prepare
    from models.data.masks import MaskTable
    from models.data.splits import split_ids

    if not (CORPUS_DIR / INDEX_NAME).exists():   # a fresh clone: the test split comes from ../shared
        print(f"no prepared corpus in {CORPUS_DIR}: preparing it once from the shared Bandai Namco archives "
              "(python -m models.data prepare)")
        print(prepare(processes=max(1, args.threads)).summary())
    embed = InstructionEmbeddings.shipped(threads=args.threads)
    t0 = time.time()
    evaluator, ev_meta = load_or_train_evaluator(embed, retrain=args.retrain_evaluator, threads=args.threads)
    print(f"evaluator ready ({time.time() - t0:.0f}s): {json.dumps(ev_meta.get('validation', {}))}")
    if args.evaluator_only:
        write_results(args.out, _clean({"settings": vars(args), "evaluator": ev_meta}))
        return 0

    if args.checkpoints is not None:
        ckpts = find_checkpoints(args.checkpoints)
        print(f"checkpoints: {ckpts or 'none'}")
        nets = {k: load_networks(p, k, args.threads) for k, p in ckpts.items()}
    else:
        ckpts = {}
        found = find_weights(args.weights, args.no_mcm_weights)
        if not args.all_rows:
            found.pop("no_mcm", None)
        print(f"exported weights: {found or 'none'}")
        nets = {k: load_weights_networks(p, k, args.threads) for k, p in found.items()}
    if args.sides_only:
        return _sides_only(args, argv, embed, nets)
    if args.add_rows:
        return _add_rows(args, argv, embed, evaluator, nets)
    strength = args.coordinator_strength
    strength_choice = None
    base = nets.get("full")
    if strength is None and base is not None:
        strength = base.settings.coordinator_strength
        if strength == 0.0 and base.coordinator_grad_fn is not None and not args.quick:
            print("choosing the coordinator strength on validation body-part cases")
            val = load_test_sets(embed, args.cases, tasks=["body_part"], split="val")["body_part"]
            strength, strength_choice = choose_coordinator_strength(evaluator, val, base)
            print(f"coordinator strength for the full row: {strength:g}")
    strength = 0.0 if strength is None else strength
    settings = {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                "frames": sequence_frames(args.windows),
                "coordinator_strength_full": strength,
                "coordinator_strength_validation": strength_choice,
                "checkpoints_found": {k: str(v) for k, v in ckpts.items()},
                "models": {k: _provenance(n) for k, n in nets.items()},
                "sampler": {k: n.settings.as_dict() for k, n in nets.items()},
                "command": shlex.join(["python", "-m", "models.eval", *(sys.argv[1:] if argv is None else argv)])}
    issue: dict = {"sequence": {}, "window0": {}}
    data = {"settings": {**settings, "partial": True}, "evaluator": ev_meta, "issue11": issue}

    def save(final=False):
        if final:
            data["settings"] = settings
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(_clean(data), indent=1))
        write_results(args.out, _clean(data))

    if "full" not in nets:
        print("no full model to evaluate")
    corpus = Corpus.load(split_ids(args.split))
    masks = MaskTable.load()
    t0 = time.time()
    issue["split"] = args.split
    tests = load_sequence_sets(embed, args.cases, windows=args.windows, tasks=args.tasks, split=args.split,
                               corpus=corpus, masks=masks)
    print(f"{args.split} cases ready ({time.time() - t0:.0f}s): {args.windows} windows, "
          f"{sequence_frames(args.windows)} frames")
    from .walks import auto_affect
    auto = auto_affect(args.weights, embed) if args.checkpoints is None else None
    for task in args.tasks:
        methods = task_rows(task, args.rows, args.all_rows)
        print(f"task {task}: {len(tests[task])} cases, rows {methods}")
        rows = evaluate_sequences(evaluator, tests[task], nets, runs=args.runs, coordinator_strength=strength,
                                  steps=args.steps, guidance=args.guidance, methods=methods, affect=auto)
        issue["sequence"][task] = {"rows": to_jsonable(rows.sequence),
                                   "per_run": {m: [seq for seq, _ in v] for m, v in rows.per_run.items()},
                                   "keeps_root_cases": int(keeps_root(tests[task].original, tests[task].target,
                                                                      KEEP_ROOT_CM).sum())}
        issue["window0"][task] = {"rows": to_jsonable(rows.window0)}
        save()
    if "full" in nets and not args.skip_sides:
        t0 = time.time()
        sides = load_side_set(embed, args.side_cases, windows=args.windows, split=args.split, corpus=corpus,
                              masks=masks)
        issue["sides"] = evaluate_sides(sides, nets["full"], runs=args.runs, coordinator_strength=strength,
                                        steps=args.steps, guidance=args.guidance)
        print(f"left/right: {np.mean(issue['sides']['edits']):.1f} % of {len(sides)} cases "
              f"(targets {issue['sides']['real']:.1f} %), {time.time() - t0:.0f}s")
        save()
    if "full" in nets and not args.skip_walks:
        issue["walks"] = evaluate_walks(nets["full"], embed, runs=args.runs, split=args.split, affect=auto,
                                        steps=args.steps, guidance=args.guidance)
        save()
    if args.checkpoints is None:
        issue["part_head"] = evaluate_part_head(args.weights, embed, args.part_cases, threads=args.threads,
                                                split=args.split)
    else:
        issue["part_head"] = {"status": "skipped: --checkpoints evaluates torch checkpoints; the part head is read "
                                        "from exported weights (manifest role 'part_head')"}
    print(f"part head: {issue['part_head'].get('status')}")
    save()
    if args.ablations and "full" in nets and "body_part" in tests:
        from .report import run_ablations
        data["ablations"] = run_ablations(evaluator, tests["body_part"].first_window(), nets["full"],
                                          REPO / "docs" / "figures")
    if args.speed and "full" not in ckpts:
        print("--speed skipped: it needs --checkpoints DIR (the reference-style loop runs the torch checkpoint)")
    if args.speed and "full" in ckpts:
        from .speed import compare
        data["speed"] = compare(ckpts["full"], threads=args.threads)
        print(json.dumps(data["speed"]))
    save(final=True)
    print(D.markdown(D.done_when(_clean(issue))))
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


def _sides_only(args, argv, embed, nets: dict) -> int:
    """``--sides-only``: the left/right section of ``args.out``'s results, rerun on the same exported weights."""
    if args.checkpoints is not None or "full" not in nets:
        raise SystemExit("--sides-only reruns exported weights (--weights), not --checkpoints")
    net = nets["full"]
    t0 = time.time()
    data = check_same_weights(args.out.with_suffix(".json"), net, "--sides-only")   # before the cases are drawn
    strength, steps, guidance = _sampler_of(args, data, net)
    sides = load_side_set(embed, args.side_cases, windows=args.windows, split=_split_of(data))
    result = replace_sides(args.out, data, net, sides, runs=args.runs, coordinator_strength=strength,
                           steps=steps, guidance=guidance, command=_command(argv))
    print(f"left/right: {np.mean(result['edits']):.1f} % of {len(sides)} cases (± {result['case_ci95']:.1f} over "
          f"the cases; targets {result['real']:.1f} %), {time.time() - t0:.0f}s; replaced in {args.out} and "
          f"{args.out.with_suffix('.json')}")
    return 0


def _split_of(data: dict) -> str:
    """The split a results file's cases were drawn on (``test`` for results written before ``--split``)."""
    return D.split_of(data.get("issue11") or {})


def _command(argv) -> str:
    return shlex.join(["python", "-m", "models.eval", *(sys.argv[1:] if argv is None else argv)])


def _sampler_of(args, data: dict, net) -> tuple[float, int | None, float | None]:
    """``(coordinator strength, steps, guidance)`` for a rerun into ``data``'s results: those given on the command
    line, else the ones those results used (so the new section is comparable with the rest)."""
    had = data.get("settings") or {}
    pick = lambda given, key: given if given is not None else had.get(key)       # noqa: E731
    strength = pick(args.coordinator_strength, "coordinator_strength_full")
    strength = net.settings.coordinator_strength if strength is None else strength
    return strength, pick(args.steps, "steps"), pick(args.guidance, "guidance")


def check_same_weights(json_path: Path, net, mode: str = "--sides-only") -> dict:
    """The results in ``json_path``, refused unless they are of ``net``'s exported weights (its provenance)."""
    if not json_path.is_file():
        raise SystemExit(f"{mode} replaces a section of {json_path}, which does not exist: run the full "
                         "evaluation first")
    data = json.loads(json_path.read_text())
    had = ((data.get("settings") or {}).get("models") or {}).get("full") or {}
    now = _clean(_provenance(net))
    if had != now:
        raise SystemExit(f"{json_path} holds the results of other weights ({had.get('model_version')!r}, not "
                         f"{now.get('model_version')!r}): {mode} only replaces a section of the same weights' "
                         "results")
    return data


def _add_rows(args, argv, embed, evaluator, nets: dict) -> int:
    """``--add-rows``: the ``--rows`` rows of ``--tasks``, run on the cases of ``args.out``'s results (same exported
    weights, same cases, windows and sampler settings) and put into them (:func:`merge_rows`)."""
    if args.checkpoints is not None or "full" not in nets:
        raise SystemExit("--add-rows runs exported weights (--weights), not --checkpoints")
    if not args.rows:
        raise SystemExit("--add-rows needs --rows (the rows to run, e.g. --rows auto)")
    net = nets["full"]
    json_path = args.out.with_suffix(".json")
    data = check_same_weights(json_path, net, "--add-rows")
    had = data["settings"]
    tasks = [t for t in args.tasks if t in (data.get("issue11") or {}).get("sequence", {})]
    if not tasks:
        raise SystemExit(f"{json_path} has none of the tasks {', '.join(args.tasks)}")
    strength, steps, guidance = _sampler_of(args, data, net)
    cases, windows, runs = had["cases"], had.get("windows", WINDOWS), had["runs"]
    print(f"adding rows {args.rows} to {', '.join(tasks)} of {json_path}: {runs} runs x {cases} cases, "
          f"{windows} windows (as those results)")
    from .walks import auto_affect
    tests = load_sequence_sets(embed, cases, windows=windows, tasks=tasks, split=_split_of(data))
    for task in tasks:
        check_same_cases(data["issue11"], task, tests[task])
    for task in tasks:
        rows = evaluate_sequences(evaluator, tests[task], nets, runs=runs, coordinator_strength=strength, steps=steps,
                                  guidance=guidance, methods=list(args.rows), affect=auto_affect(args.weights, embed))
        merge_rows(data["issue11"], task, rows)
    data["settings"].setdefault("added_rows", []).append({"rows": list(args.rows), "tasks": tasks,
                                                          "command": _command(argv)})
    json_path.write_text(json.dumps(_clean(data), indent=1))
    rerender(json_path, args.out)
    print(D.markdown(D.done_when(data["issue11"])))
    print(f"added to {args.out} and {json_path}")
    return 0


def check_same_cases(issue: dict, task: str, test) -> None:
    """Refuse to add rows drawn on other cases than ``issue``'s ``task`` tables: the real-data row's Moved (the
    targets' mean distance from their sources) must be the one these cases give."""
    from .measures import keypoint_cm

    real = next((r for r in issue["sequence"][task].get("rows", []) if r["method"] == "real"), None)
    if real is None or "Moved cm" not in real.get("metrics", {}):
        raise SystemExit(f"the {task} results have no real-data row to check the cases against: rerun them in full")
    had, now = real["metrics"]["Moved cm"]["mean"], float(keypoint_cm(test.target, test.original).mean())
    if not math.isclose(had, now, rel_tol=1e-6, abs_tol=1e-6):
        raise SystemExit(f"the {task} cases drawn now are not those of the results (real Moved {now:.4f} cm, the "
                         f"results' {had:.4f}): the corpus or the case sampler changed; rerun the evaluation in full")


def merge_rows(issue: dict, task: str, rows) -> None:
    """Put ``rows`` (:class:`~.multiwindow.SequenceRows`) into ``issue``'s ``sequence`` and ``window0`` tables of
    ``task`` (a row of the same method is replaced; the rows stay in table order) and its runs into ``per_run``."""
    from .harness import METHODS

    for section, new in (("sequence", to_jsonable(rows.sequence)), ("window0", to_jsonable(rows.window0))):
        table = issue.setdefault(section, {}).setdefault(task, {})
        kept = [r for r in table.get("rows", []) if r["method"] not in {n["method"] for n in new}]
        table["rows"] = sorted(kept + new, key=lambda r: METHODS.index(r["method"]))
    per_run = issue["sequence"][task].setdefault("per_run", {})
    per_run.update({m: [seq for seq, _ in v] for m, v in rows.per_run.items()})


def _provenance(net) -> dict:
    """What ``results.json`` records of a model (``settings.models``): its provenance without the unknowns."""
    return {key: v for key, v in net.provenance.items() if v is not None}


def replace_sides(out: Path, data: dict, net, sides, *, runs: int, coordinator_strength: float, steps=None,
                  guidance=None, command: str) -> dict:
    """Run the left/right cases ``sides`` (:func:`load_side_set`) on ``net``, replace the ``issue11.sides``
    section of ``data`` (``out``'s ``.json`` as :func:`check_same_weights` returned it for ``net``) and write
    both ``out``'s ``.json`` and ``out`` (``results.md``). The section records ``command``. Returns it."""
    json_path = out.with_suffix(".json")
    result = evaluate_sides(sides, net, runs=runs, coordinator_strength=coordinator_strength, steps=steps,
                            guidance=guidance)
    result["command"] = command
    data.setdefault("issue11", {})["sides"] = _clean(result)
    json_path.write_text(json.dumps(data, indent=1))
    rerender(json_path, out)
    return result


if __name__ == "__main__":
    raise SystemExit(main())
