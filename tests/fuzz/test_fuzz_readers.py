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

from . import mutate_bvh, mutate_npz
from .harness import clip_problem, run_cases

FAST_SEED = 16
LONG_SEED = int(os.environ.get("MOTIONREFIT_FUZZ_SEED", time.strftime("%Y%m%d")))
FAST = {"bvh": 1200, "npz": 600}
LONG = {"bvh": 12000, "npz": 3000}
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
