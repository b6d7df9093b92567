"""Batch benchmark: clips per minute for one job file run by 1 and 2 local workers and by a 2-worker Dask cluster.

    python tools/batch_bench.py [--jobs 200] [--clips 8] [--seconds 4] [--steps N] [--weights DIR]
                                [--modes local1,local2,cluster2] [--out DIR]

Generates ``--clips`` procedural walks (BVH, varied pace and frame rate) and one job file that expands
(inputs x instructions x seeds) to ``--jobs`` edits written as ``.usdc``; runs it through
``python -m motionrefit_addon batch`` once per mode in a fresh process (so the time includes starting
the workers and loading the networks, as a user sees it); for ``cluster2`` it first starts a scheduler
and two workers as separate processes on 127.0.0.1 (their start-up is timed and reported apart: a
farm's cluster is already running) and tears them down afterwards. Then it checks that every mode wrote
byte-identical files. Prints a table; the last line is one JSON object. Not a test: run it with
``nice -n 10`` on a quiet machine and say what else was running.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

INSTRUCTIONS = ["walk like an old man", "raise the left arm higher", "wave with the right hand",
                "walk happily", "kick with the left leg"]


def make_library(folder: Path, clips: int, seconds: float) -> list[Path]:
    from motionrefit_addon.demo import walk_clip
    from motionrefit_addon.io.bvh import write_bvh
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(clips):
        fps = (30.0, 24.0, 60.0, 25.0)[i % 4]
        path = folder / f"walk_{i:02d}.bvh"
        write_bvh(walk_clip(seconds, fps, period=0.9 + 0.1 * i, seed=i), path)
        paths.append(path)
    return paths


def job_file(path: Path, library: Path, out: str, jobs: int, clips: int, steps: int | None) -> int:
    """A job file of ``jobs`` edits: one entry whose cross product (clips x instructions x seeds) is the
    batch when it comes out exact (8 clips x 5 instructions x 5 seeds = 200), else the first ``jobs``
    of that product listed one by one."""
    per_clip = max(1, -(-jobs // clips))
    instructions = INSTRUCTIONS[:min(len(INSTRUCTIONS), per_clip)]
    seeds = list(range(-(-per_clip // len(instructions))))
    output = out + "/{stem}_{instruction}_s{seed}.usdc"
    common = {"steps": steps} if steps is not None else {}
    if clips * len(instructions) * len(seeds) == jobs:
        entries = [{"input": str(library / "*.bvh"), "instruction": instructions, "seed": seeds,
                    "output": output, **common}]
    else:
        product = [(f, t, s) for f in sorted(library.glob("*.bvh")) for t in instructions for s in seeds][:jobs]
        entries = [{"input": str(f), "instruction": t, "seed": s, "output": output, **common} for f, t, s in product]
    path.write_text(json.dumps({"jobs": entries}, indent=1))
    return jobs


def digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.is_file() and not p.name.startswith(".")}


def run_mode(name: str, jobs_path: Path, weights: str | None, extra: list[str], env: dict) -> dict:
    cmd = [sys.executable, "-m", "motionrefit_addon", "batch", str(jobs_path), "-q", *extra]
    if weights:
        cmd += ["--weights", weights]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=7200)
    wall = time.perf_counter() - t0
    tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    if proc.returncode != 0:
        raise SystemExit(f"{name}: batch failed (exit {proc.returncode}): {tail}\n{proc.stderr[-2000:]}")
    return {"mode": name, "wall_s": wall, "summary": tail}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--clips", type=int, default=8, help="source clips in the generated library")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each source clip")
    ap.add_argument("--steps", type=int, default=None, help="denoising steps (default: the weights' setting)")
    ap.add_argument("--weights", default=None, help="weights folder (default: the shipped weights)")
    ap.add_argument("--modes", default="local1,local2,cluster2",
                    help="comma list of localN (N local workers) and clusterN (an N-worker loopback Dask cluster)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one, removed afterwards)")
    args = ap.parse_args(argv)

    from motionrefit_addon.batch import LoopbackCluster
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="motionrefit-batch-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.setdefault("OMP_NUM_THREADS", "1")
    rows, outputs = [], {}
    try:
        library = work / "library"
        make_library(library, args.clips, args.seconds)
        for mode in args.modes.split(","):
            mode = mode.strip()
            kind, n = mode.rstrip("0123456789"), int(mode[len(mode.rstrip("0123456789")):] or 1)
            jobs_path = work / f"{mode}.json"
            count = job_file(jobs_path, library, f"out_{mode}", args.jobs, args.clips, args.steps)
            if kind == "local":
                row = run_mode(mode, jobs_path, args.weights, ["--workers", str(n)], env)
                row["startup_s"] = None
            elif kind == "cluster":
                t0 = time.perf_counter()
                with LoopbackCluster(work / f"dask_{mode}", n, pythonpath=[str(REPO)]) as cluster:
                    startup = time.perf_counter() - t0
                    row = run_mode(mode, jobs_path, args.weights, ["--cluster", cluster.address], env)
                row["startup_s"] = startup
            else:
                raise SystemExit(f"unknown mode {mode!r}: use localN or clusterN")
            row["jobs"] = count
            row["clips_per_min"] = 60.0 * count / row["wall_s"]
            rows.append(row)
            outputs[mode] = digests(work / f"out_{mode}")
            print(f"{mode:<10} {count} jobs in {row['wall_s']:7.1f} s  {row['clips_per_min']:6.1f} clips/min"
                  + (f"  (cluster start-up {row['startup_s']:.1f} s, not counted)" if row["startup_s"] else ""),
                  flush=True)
        first = next(iter(outputs.values()))
        identical = all(d == first for d in outputs.values()) and len(first) == rows[0]["jobs"]
        print(f"outputs: {len(first)} files per mode, byte-identical across {', '.join(outputs)}: "
              f"{'yes' if identical else 'NO'}")
        print(json.dumps({"seconds_per_clip": args.seconds, "cores": os.cpu_count(), "identical": identical,
                          "modes": {r["mode"]: {"jobs": r["jobs"], "wall_s": round(r["wall_s"], 2),
                                                "clips_per_min": round(r["clips_per_min"], 1),
                                                "cluster_startup_s": None if r["startup_s"] is None
                                                else round(r["startup_s"], 2)} for r in rows}}))
        return 0 if identical else 1
    finally:
        if not args.out:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
