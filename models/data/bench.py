"""Sampler throughput: windows per second on one core.

Rates are windows per **CPU second of this process** (``time.process_time``), which is what one
core delivers even when the shared machine is busy; the wall-clock rate is printed beside it.
The DTW alignments of the style pairs are computed before timing (a long run computes each once;
:meth:`TripletSampler.precompute_alignments` caches them on disk).
"""
from __future__ import annotations

import time

import numpy as np

from .corpus import CORPUS_DIR, Corpus
from .splits import split_ids
from .triplets import CoordinatorSampler, TripletSampler


def _rate(fn, batch: int, seconds: float) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    fn(batch, rng)  # warm-up
    n, cpu0, wall0 = 0, time.process_time(), time.perf_counter()
    while time.process_time() - cpu0 < seconds:
        fn(batch, rng)
        n += batch
    return n / (time.process_time() - cpu0), n / (time.perf_counter() - wall0)


def run_bench(batch: int = 256, seconds: float = 10.0, corpus: Corpus | None = None,
              alignment_cache=CORPUS_DIR / "alignments-train.npz") -> str:
    corpus = corpus if corpus is not None else Corpus.load(split_ids("train"))
    cpu0 = time.process_time()
    triplets = TripletSampler(corpus, split="train")
    setup = time.process_time() - cpu0
    cpu0 = time.process_time()
    computed = triplets.precompute_alignments(alignment_cache)
    align = time.process_time() - cpu0
    tr_cpu, tr_wall = _rate(triplets.sample, batch, seconds)
    co_cpu, co_wall = _rate(CoordinatorSampler(corpus, split="train").sample, batch, seconds)
    return (f"corpus: {len(corpus)} training clips, {int(corpus.lengths.sum())} model-rate frames; sampler set-up "
            f"{setup:.1f} s; DTW alignments of {sum(len(v) for v in triplets.style_pairs.values())} style pairs: "
            f"{computed} computed in {align:.1f} CPU s (the rest from the cache)\n"
            f"TripletSampler:     {tr_cpu:8.0f} windows per CPU second ({tr_wall:.0f}/s wall clock), batch {batch}\n"
            f"CoordinatorSampler: {co_cpu:8.0f} windows per CPU second ({co_wall:.0f}/s wall clock), batch {batch}")
