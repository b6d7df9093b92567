"""``python -m models.eval``: Table 1 of the paper on our test split, written to ``docs/results.md``.

    python -m models.eval [--weights motionrefit_addon/weights] [--no-mcm-weights models/eval/weights/no_mcm]
                          [--checkpoints DIR] [--runs 10] [--cases 64] [--threads 2]
                          [--ablations] [--retrain-evaluator] [--evaluator-only]

* on a fresh clone the Bandai Namco corpus is first prepared from ``../shared`` (as ``python -m
  models.data prepare`` does, a few minutes, once);
* the retrieval evaluator is loaded from ``models/eval/weights/evaluator.pt`` (retrained
  deterministically when missing or with ``--retrain-evaluator``);
* by default the models are the exported ONNX weights, run by the add-on's own engine: the shipped
  ``motionrefit_addon/weights`` (full model) and ``models/eval/weights/no_mcm`` (the same recipe trained
  with ``data.fixed_pairs_only``, the "w/o MotionCutMix" row), so a fresh clone reproduces the table;
* ``--checkpoints DIR``: evaluate ``DIR/*/last.pt`` from ``models.train`` (torch) instead; the checkpoint
  trained with ``data.fixed_pairs_only`` is the "w/o MotionCutMix" row, the other one the full model
  (``--speed`` needs it: the reference-style loop runs the torch checkpoint);
* rows without a checkpoint are reported as "not trained".
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .pipeline import (EVALUATOR_PATH, NO_MCM_WEIGHTS, REPO, SHIPPED_WEIGHTS, TASK_TITLES,
                       choose_coordinator_strength, evaluate_task, find_checkpoints, find_weights,
                       load_networks, load_weights_networks,
                       load_or_train_evaluator, load_test_sets, markdown_table, to_jsonable)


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
    ap.add_argument("--tasks", nargs="*", default=list(TASK_TITLES))
    ap.add_argument("--ablations", action="store_true", help="also sweep coordinator strength and steps (body-part task)")
    ap.add_argument("--speed", action="store_true", help="also time the add-on sampler vs the reference-style loop")
    ap.add_argument("--speed-only", action="store_true",
                    help="only time the speed comparison and add it to an existing results.json/results.md")
    ap.add_argument("--retrain-evaluator", action="store_true")
    ap.add_argument("--evaluator-only", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results.md")
    args = ap.parse_args(argv)
    if args.cases % 32:
        ap.error("--cases must be a multiple of 32 (retrieval galleries hold 32)")

    import torch

    torch.set_num_threads(args.threads)
    if args.speed_only:
        from .report import rerender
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

    from models.data.corpus import CORPUS_DIR, INDEX_NAME, prepare

    if not (CORPUS_DIR / INDEX_NAME).exists():   # a fresh clone: the test split comes from ../shared
        print(f"no prepared corpus in {CORPUS_DIR}: preparing it once from the shared Bandai Namco archives "
              "(python -m models.data prepare)")
        print(prepare(processes=max(1, args.threads)).summary())
    embed = InstructionEmbeddings.shipped(threads=args.threads)
    t0 = time.time()
    evaluator, ev_meta = load_or_train_evaluator(embed, retrain=args.retrain_evaluator, threads=args.threads)
    print(f"evaluator ready ({time.time() - t0:.0f}s): {json.dumps(ev_meta.get('validation', {}))}")
    if args.evaluator_only:
        from .report import write_report
        write_report(args.out, ev_meta, {}, {}, vars(args), {})
        return 0

    if args.checkpoints is not None:
        ckpts = find_checkpoints(args.checkpoints)
        print(f"checkpoints: {ckpts or 'none'}")
        nets = {k: load_networks(p, k, args.threads) for k, p in ckpts.items()}
    else:
        ckpts = {}
        found = find_weights(args.weights, args.no_mcm_weights)
        print(f"exported weights: {found or 'none'}")
        nets = {k: load_weights_networks(p, k, args.threads) for k, p in found.items()}
    strength = args.coordinator_strength
    strength_choice = None
    base = nets.get("full")
    if strength is None and base is not None:
        strength = float(base.sampler_defaults.get("coordinator_strength", 0.0))
        if strength == 0.0 and base.coordinator_grad_fn is not None:
            print("choosing the coordinator strength on validation body-part cases")
            val = load_test_sets(embed, args.cases, tasks=["body_part"], split="val")["body_part"]
            strength, strength_choice = choose_coordinator_strength(evaluator, val, base)
            print(f"coordinator strength for the full row: {strength:g}")
    strength = 0.0 if strength is None else strength
    tests = load_test_sets(embed, args.cases, tasks=args.tasks)
    tables, raw = {}, {}
    for task in args.tasks:
        print(f"task {task}: {len(tests[task])} cases")
        rows = evaluate_task(evaluator, tests[task], nets, runs=args.runs, steps=args.steps, guidance=args.guidance,
                             coordinator_strength=strength, coordinator_steps=None)
        tables[task] = markdown_table(rows)
        raw[task] = to_jsonable(rows)
        print(tables[task])
        partial = {"command": "python -m models.eval " + " ".join(sys.argv[1:] if argv is None else argv),
                   "runs": args.runs, "cases": args.cases, "coordinator_strength_full": strength,
                   "coordinator_strength_validation": strength_choice, "partial": True}
        from .report import write_report as _write
        _write(args.out, ev_meta, tables, raw, partial, {})   # keep finished tasks if the run is cut short
        args.out.with_suffix(".json").write_text(json.dumps({"settings": partial, "evaluator": ev_meta,
                                                             "tables": raw}, indent=1))
    ablations = {}
    if args.ablations and "full" in nets and "body_part" in tests:
        from .report import run_ablations
        ablations = run_ablations(evaluator, tests["body_part"], nets["full"], REPO / "docs" / "figures")
    speed = None
    if args.speed and "full" not in ckpts:
        print("--speed skipped: it needs --checkpoints DIR (the reference-style loop runs the torch checkpoint)")
    if args.speed and "full" in ckpts:
        from .speed import compare
        speed = compare(ckpts["full"], threads=args.threads)
        print(json.dumps(speed))
    settings = {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                "coordinator_strength_full": strength,
                "coordinator_strength_validation": strength_choice,
                "checkpoints_found": {k: str(v) for k, v in ckpts.items()},
                "models": {k: {key: n.sampler_defaults.get(key) for key in ("weights", "checkpoint", "model_version",
                                                                          "step", "fixed_pairs_only")
                               if n.sampler_defaults.get(key) is not None} for k, n in nets.items()},
                "sampler": {k: n.sampler_defaults for k, n in nets.items()},
                "command": "python -m models.eval " + " ".join(sys.argv[1:] if argv is None else argv)}
    from .report import write_report
    write_report(args.out, ev_meta, tables, raw, settings, ablations, speed)
    (args.out.with_suffix(".json")).write_text(json.dumps({"settings": settings, "evaluator": ev_meta,
                                                           "tables": raw, "ablations": ablations,
                                                           "speed": speed}, indent=1))
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
