"""``python -m models.data <command>``: corpus preparation and inspection.

Commands:

* ``prepare [--bandai DIR] [--processes N]``: unpack the archives and retarget every clip into
  ``cache/corpus`` (incremental; prints skipped clips and why).
* ``splits``: write ``models/data/splits.json`` (by take, stratified; see ``splits.py``).
* ``stats [--markdown]``: clips, hours and frames per content and style, per split.
* ``check-masks``: motion-energy check of ``annotations/masks.json`` against the clips.
* ``normalizer``: fit ``models/data/normalizer.json`` over training windows (``--velocity``: model v2's
  ``normalizer_v2.json``, the same ranges with the pelvis's ground-plane channels as per-frame velocities).
* ``sheet --out docs/figures/triplets.png``: stick-figure sheet of a few triplets.
* ``bench``: triplet-sampler throughput (windows/s) on one core.
* ``pack [--out FILE] [--text]``: the train and val splits in one file for another machine
  (``cache/pack/corpus-v<version>.npz``, 10.4 MB; see ``pack.py``); ``--text`` adds the
  instruction-embedding table gathered so far (float16, about 0.7 kB per sentence).
* ``examples``: write the panel's example instructions, ``motionrefit_addon/instruction_examples.json``, from
  the train phrasings of ``annotations/instructions.json`` (``examples.py``).
* ``text-coverage``: for held-out instructions, the share whose nearest training instruction (shipped text
  encoder, cosine) asks for the right content / part / side / amount (``text_coverage.py``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .paths import CACHE

CACHE_TEXT = CACHE / "text"


def _single_core() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def cmd_prepare(args) -> int:
    from .corpus import prepare
    from .paths import ensure_bandai_unpacked
    root = Path(args.bandai) if args.bandai else ensure_bandai_unpacked()
    report = prepare(root, processes=args.processes)
    print(report.summary())
    return 0


def cmd_splits(args) -> int:
    from .corpus import bandai_files
    from .labels import parse_stem
    from .paths import ensure_bandai_unpacked
    from .splits import SPLITS_PATH, make_splits, save_splits
    root = Path(args.bandai) if args.bandai else ensure_bandai_unpacked()
    labels = [parse_stem(p.stem) for p in bandai_files(root)]
    splits = make_splits(labels)
    save_splits(splits)
    print(f"wrote {SPLITS_PATH}: " + ", ".join(f"{k} {len(v)}" for k, v in splits.items()))
    return 0


def cmd_stats(args) -> int:
    from .stats import corpus_table
    print(corpus_table(markdown=args.markdown))
    return 0


def cmd_check_masks(args) -> int:
    from .stats import check_masks_report
    text, flagged = check_masks_report(verbose=args.verbose)
    print(text)
    return 0


def cmd_normalizer(args) -> int:
    from .normalizer import NORMALIZER_PATH, NORMALIZER_V2_PATH, fit_normalizer, fit_velocity_normalizer
    if args.velocity:
        norm, path = fit_velocity_normalizer(), NORMALIZER_V2_PATH
    else:
        norm, path = fit_normalizer(), NORMALIZER_PATH
    mpu = norm.metres_per_unit()
    print(f"wrote {path}: {norm.kind}, {len(norm.lo)} ranges; 1 feature unit = "
          f"{100 * mpu.min():.1f}-{100 * mpu.max():.1f} cm (pelvis {100 * mpu[:3].max():.0f} cm)")
    return 0


def cmd_sheet(args) -> int:
    from .sheet import draw_sheet
    out = draw_sheet(Path(args.out), seed=args.seed)
    print(f"wrote {out}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    print(run_bench(batch=args.batch, seconds=args.seconds))
    return 0


def cmd_pack(args) -> int:
    from .pack import build_pack
    text = None
    if args.text:
        tables = sorted((CACHE_TEXT).glob("instructions-*.npz"), key=lambda p: p.stat().st_mtime)
        if not tables:
            print(f"--text: no instruction-embedding table in {CACHE_TEXT} (training writes one)", file=sys.stderr)
            return 1
        text = tables[-1]
    report = build_pack(Path(args.out) if args.out else None, text_table=text)
    print(report.summary())
    return 0


def cmd_text_coverage(args) -> int:
    from models.text_cache import InstructionEmbeddings
    from motionrefit_addon.core.text import TextEncoder
    from motionrefit_addon.core.weights import load_manifest

    from .corpus import Corpus
    from .splits import split_ids
    from .text_coverage import coverage_table, text_coverage
    encoder = TextEncoder.from_manifest(load_manifest(None), threads=1)
    # the training run's embedding table holds most training sentences already: read it, never save it
    # (training rewrites it); the rest come from --embeddings (this command's own table) or the encoder
    own = InstructionEmbeddings(encoder.embed, args.embeddings)
    shared = CACHE_TEXT / f"instructions-{encoder.sha256[:16]}.npz"
    embed = InstructionEmbeddings(own, shared) if shared.is_file() else own
    results = text_coverage(embed, Corpus.load(split_ids("train")), Corpus.load(split_ids(args.split)),
                            heldout_split=args.split, kinds=args.kinds.split(","), n_train=args.train,
                            n_heldout=args.heldout, seed=args.seed,
                            instructions_path=Path(args.instructions) if args.instructions else None,
                            config_path=Path(args.config) if args.config else None)
    own.save()
    print(coverage_table(results, markdown=args.markdown))
    if args.misses:
        for r in results:
            for held, near, field in r.misses:
                print(f"{r.kind} wrong {field}: {held!r} -> {near!r}")
    return 0


def cmd_examples(args) -> int:
    from .examples import EXAMPLES_PATH, write_examples
    out = write_examples(Path(args.out) if args.out else EXAMPLES_PATH)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare", help="retarget the Bandai clips into cache/corpus")
    p.add_argument("--bandai", help="an unpacked Bandai folder (default: unpack the shared archives)")
    p.add_argument("--processes", type=int, default=2)
    p.set_defaults(func=cmd_prepare)
    p = sub.add_parser("splits", help="write models/data/splits.json")
    p.add_argument("--bandai")
    p.set_defaults(func=cmd_splits)
    p = sub.add_parser("stats", help="corpus table per content/style/split")
    p.add_argument("--markdown", action="store_true")
    p.set_defaults(func=cmd_stats)
    p = sub.add_parser("check-masks", help="motion-energy check of the content masks")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_check_masks)
    p = sub.add_parser("normalizer", help="fit models/data/normalizer.json (--velocity: normalizer_v2.json)")
    p.add_argument("--velocity", action="store_true",
                   help="model v2: normalizer.json's ranges with the pelvis's ground channels as velocities")
    p.set_defaults(func=cmd_normalizer)
    p = sub.add_parser("sheet", help="stick-figure sheet of triplets")
    p.add_argument("--out", default="docs/figures/triplets.png")
    p.add_argument("--seed", type=int, default=3)
    p.set_defaults(func=cmd_sheet)
    p = sub.add_parser("bench", help="sampler throughput on one core")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seconds", type=float, default=10.0)
    p.set_defaults(func=cmd_bench)
    p = sub.add_parser("pack", help="train + val in one file (cache/pack/corpus-v<version>.npz)")
    p.add_argument("--out", help="output file (default cache/pack/corpus-v<corpus version>.npz)")
    p.add_argument("--text", action="store_true",
                   help="include the instruction-embedding table of cache/text (the newest)")
    p.set_defaults(func=cmd_pack)
    p = sub.add_parser("examples",
                       help="write the panel's example instructions (motionrefit_addon/instruction_examples.json)")
    p.add_argument("--out", help="output file (default: the add-on's instruction_examples.json)")
    p.set_defaults(func=cmd_examples)
    p = sub.add_parser("text-coverage", help="held-out instructions whose nearest training instruction is right")
    p.add_argument("--train", type=int, default=10000, help="training instructions drawn per kind")
    p.add_argument("--heldout", type=int, default=2000, help="held-out instructions drawn per kind")
    p.add_argument("--split", default="test", choices=("val", "test"), help="split of the held-out draws")
    p.add_argument("--kinds", default="body_part,style,adjust")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--instructions", help="another instructions.json (default: annotations/instructions.json)")
    p.add_argument("--config", help="training config whose triplet settings the training draws use "
                                    "(default models/configs/v2.json)")
    p.add_argument("--embeddings", help="an .npz table of sentence embeddings this command reads and extends "
                                        "(e.g. /tmp/text-coverage.npz); default: memory only")
    p.add_argument("--markdown", action="store_true")
    p.add_argument("--misses", action="store_true", help="print examples of wrong nearest sentences")
    p.set_defaults(func=cmd_text_coverage)
    args = parser.parse_args(argv)
    _single_core()
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
