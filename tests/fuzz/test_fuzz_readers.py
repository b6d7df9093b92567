"""Fuzzing the readers (issue 16): thousands of mutated real files through the same loading path
the command line uses (``cli.load_input``: reader + retarget/FK + Clip). Every case must either
load into a finite Clip or be refused with the project's own error, within a time limit.

Fast, seeded runs are part of ``make test``; the long runs (>= 10,000 BVH and >= 2,000 .npz
cases, a different seed each day unless ``MOTIONREFIT_FUZZ_SEED`` is set) run with
``python tools/run_tests.py tests/fuzz -m fuzz_long -s``.
"""
from __future__ import annotations

import os
import time

import pytest

from motionrefit_addon.cli import CliError, UsageError, load_input
from motionrefit_addon.io.bvh import BvhError
from motionrefit_addon.io.npz import NpzError

from . import mutate_bvh, mutate_json, mutate_npz
from .harness import clip_problem, run_cases

FAST_SEED = 16
LONG_SEED = int(os.environ.get("MOTIONREFIT_FUZZ_SEED", time.strftime("%Y%m%d")))
FAST = {"bvh": 1000, "npz": 500, "jobs": 200, "manifest": 300}   # ~10 s idle, ~30 s on a busy machine
LONG = {"bvh": 12000, "npz": 3000, "jobs": 3000, "manifest": 3000}
TIME_LIMIT = 5.0   # seconds per case; a 12-frame take loads in ~15 ms


def _loader(path, payload):
    def thunk():
        if isinstance(payload, bytes):
            path.write_bytes(payload)
        else:
            path.write_bytes(payload.encode("utf-8", "surrogateescape"))
        return load_input(path).clip
    return thunk


def _run(kind, seeds, count, seed, tmp_path):
    module = mutate_bvh if kind == "bvh" else mutate_npz
    path = tmp_path / f"case.{kind}"
    cases = ((label, _loader(path, payload)) for label, payload in module.cases(seeds, count, seed))
    stats = run_cases(kind, cases, allowed=(BvhError, NpzError, CliError, UsageError), check=clip_problem,
                      time_limit=TIME_LIMIT)
    print("\n" + stats.report())
    assert stats.cases == count
    assert stats.failed == 0, stats.report()
    assert stats.refused > count // 2 and stats.accepted > 0, stats.summary()  # the mutations do bite
    return stats


def test_fuzz_bvh_fast(bvh_seeds, tmp_path):
    _run("bvh", bvh_seeds, FAST["bvh"], FAST_SEED, tmp_path)


def test_fuzz_npz_fast(npz_seeds, tmp_path):
    _run("npz", npz_seeds, FAST["npz"], FAST_SEED, tmp_path)


@pytest.mark.fuzz_long
def test_fuzz_bvh_long(bvh_seeds, tmp_path):
    _run("bvh", bvh_seeds, LONG["bvh"], LONG_SEED, tmp_path)


@pytest.mark.fuzz_long
def test_fuzz_npz_long(npz_seeds, tmp_path):
    _run("npz", npz_seeds, LONG["npz"], LONG_SEED, tmp_path)


# ------------------------------------------------------------------ job files and manifests
def _run_jobs(count, seed, tmp_path, npz_path):
    """Mutated job files through the whole ``batch`` command (weights folder missing, so a job that
    passes validation fails fast at the weights): the exit code must be 1 or 2 and nothing may
    reach the "unexpected" path or print a traceback."""
    import contextlib
    import io

    from motionrefit_addon.cli import run

    doc = {"defaults": {"steps": 2, "seed": 1},
           "jobs": [{"input": str(npz_path), "instruction": "raise the left arm", "output": "out/a.npz",
                     "frames": [5, 40], "guidance": 2.0, "keep_root_path": True},
                    {"input": "walk.bvh", "instruction": "wave", "output": "b.usda", "in_place": False}]}
    path = tmp_path / "jobs.json"

    def thunk_for(raw):
        def thunk():
            path.write_bytes(raw)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = run(["batch", str(path), "--weights", str(tmp_path / "no-weights"), "-q"])
            return rc, err.getvalue()
        return thunk

    def check(value):
        rc, err = value
        if rc not in (1, 2) or "Traceback" in err or "unexpected" in err:
            return f"exit {rc}: {err[-300:]}"
        return None

    cases = ((label, thunk_for(raw)) for label, raw in mutate_json.cases(doc, count, seed))
    stats = run_cases("jobs", cases, allowed=(), check=check, time_limit=TIME_LIMIT,
                      check_name="wrong exit codes or tracebacks")
    print("\n" + stats.report())
    assert stats.cases == count and stats.failed == 0, stats.report()


def _run_manifest(count, seed, tmp_path, tiny_weights):
    import json
    import shutil

    from motionrefit_addon.core.weights import WeightsError, load_manifest

    folder = tmp_path / "weights"
    shutil.copytree(tiny_weights, folder)
    doc = json.loads((folder / "manifest.json").read_text())

    def thunk_for(raw):
        def thunk():
            (folder / "manifest.json").write_bytes(raw)
            return load_manifest(folder)
        return thunk

    def check(manifest):
        for wf in manifest.files.values():
            if not (isinstance(wf.bytes, int) and wf.bytes >= 0 and wf.path.is_file()):
                return f"accepted a bad file entry {wf}"
        return None

    cases = ((label, thunk_for(raw)) for label, raw in mutate_json.cases(doc, count, seed))
    stats = run_cases("manifest", cases, allowed=(WeightsError,), check=check, time_limit=TIME_LIMIT,
                      check_name="bad entries accepted")
    print("\n" + stats.report())
    assert stats.cases == count and stats.failed == 0, stats.report()
    assert stats.refused > count // 4 and stats.accepted > 0, stats.summary()


@pytest.fixture
def npz_file(tmp_path):
    from motionrefit_addon.demo import walk_clip
    from motionrefit_addon.io.npz import write_npz
    return write_npz(walk_clip(2.0, 30.0), tmp_path / "walk.npz")


def test_fuzz_jobs_fast(tmp_path, npz_file):
    _run_jobs(FAST["jobs"], FAST_SEED, tmp_path, npz_file)


def test_fuzz_manifest_fast(tmp_path, tiny_weights):
    _run_manifest(FAST["manifest"], FAST_SEED, tmp_path, tiny_weights)


@pytest.mark.fuzz_long
def test_fuzz_jobs_long(tmp_path, npz_file):
    _run_jobs(LONG["jobs"], LONG_SEED, tmp_path, npz_file)


@pytest.mark.fuzz_long
def test_fuzz_manifest_long(tmp_path, tiny_weights):
    _run_manifest(LONG["manifest"], LONG_SEED, tmp_path, tiny_weights)
