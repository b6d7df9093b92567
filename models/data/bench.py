"""Sampler throughput: windows per second on one core (run with ``OMP_NUM_THREADS=1``; the
``bench`` command sets it)."""
from __future__ import annotations

import time

import numpy as np

from .corpus import Corpus
from .splits import split_ids
from .triplets import CoordinatorSampler, TripletSampler


def _rate(fn, batch: int, seconds: float) -> float:
    rng = np.random.default_rng(0)
    fn(batch, rng)  # warm-up (DTW alignments are cached on first use)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn(batch, rng)
        n += batch
    return n / (time.perf_counter() - t0)


def run_bench(batch: int = 256, seconds: float = 10.0, corpus: Corpus | None = None) -> str:
    corpus = corpus if corpus is not None else Corpus.load(split_ids("train"))
    t0 = time.perf_counter()
    triplets = TripletSampler(corpus, split="train")
    setup = time.perf_counter() - t0
    warm = TripletSampler(corpus, split="train")
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    for _ in range(20):  # fill the DTW cache the way a long run does
        warm.sample(batch, rng)
    triplets._warp_cache = warm._warp_cache
    warm_s = time.perf_counter() - t0
    tr = _rate(triplets.sample, batch, seconds)
    co = _rate(CoordinatorSampler(corpus, split="train").sample, batch, seconds)
    return (f"corpus: {len(corpus)} training clips, {int(corpus.lengths.sum())} model-rate frames; "
            f"sampler set-up {setup:.1f} s, first {20 * batch} triplets (DTW cache filling) {warm_s:.1f} s\n"
            f"TripletSampler:     {tr:8.0f} windows/s (batch {batch}, one core)\n"
            f"CoordinatorSampler: {co:8.0f} windows/s (batch {batch}, one core)")
