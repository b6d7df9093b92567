"""Run many independent :func:`~motionrefit_addon.core.sampler.edit_keypoints` calls in lock-step,
so that their network calls become one batched call per denoising step.

The sampler is written for one clip at a time (the add-on's case) and calls the injected network
functions with batch 2 (denoiser) or 1 (coordinator). Evaluation edits hundreds of clips; running
them one after the other costs ``clips x steps`` small network calls. Here every clip runs in its
own thread; each thread's network call is parked until every live thread has made its call, then
all parked calls of the same function are concatenated along axis 0, run once, and split back.
The sampler itself is untouched, so the evaluated loop *is* the shipped loop.

Determinism: parked calls are concatenated in worker order, so a batch's composition and row
order do not depend on thread scheduling.
"""
from __future__ import annotations

import threading
from typing import Callable, Sequence

import numpy as np


class LockstepBatcher:
    """Collects calls from ``num_workers`` threads and runs them as batched calls.

    ``batched_fns`` maps a name to a function taking arrays batched along axis 0 and returning an
    array or a tuple of arrays batched along axis 0 (e.g. the coordinator's ``(score, grad)``).
    Workers call :meth:`call` (or a function from :meth:`fn`) and must call :meth:`finish` when
    they stop, also on error, so the others are not kept waiting."""

    def __init__(self, batched_fns: dict[str, Callable], num_workers: int):
        self._fns = dict(batched_fns)
        self._active = int(num_workers)
        self._cv = threading.Condition()
        self._pending: list[tuple[int, int, str, tuple]] = []  # (worker, ticket, name, args)
        self._results: dict[int, object] = {}
        self._ticket = 0
        self.batched_calls = 0  #: how many batched network calls were made

    def fn(self, name: str, worker: int) -> Callable:
        """A per-worker stand-in for network function ``name`` with the unbatched signature."""
        return lambda *args: self.call(name, worker, *args)

    def call(self, name: str, worker: int, *args):
        with self._cv:
            ticket = self._ticket
            self._ticket += 1
            self._pending.append((worker, ticket, name, args))
            self._flush_if_complete()
            while ticket not in self._results:
                self._cv.wait()
            out = self._results.pop(ticket)
        if isinstance(out, BaseException):
            raise out
        return out

    def finish(self) -> None:
        """A worker is done (finished, cancelled or failed): stop waiting for it."""
        with self._cv:
            self._active -= 1
            self._flush_if_complete()

    def _flush_if_complete(self) -> None:
        if not self._pending or len(self._pending) < self._active:
            return
        pending = sorted(self._pending, key=lambda p: (p[0], p[1]))
        self._pending = []
        for name in sorted({p[2] for p in pending}):
            group = [p for p in pending if p[2] == name]
            try:
                sizes = [len(np.asarray(p[3][0])) for p in group]
                stacked = [np.concatenate([np.asarray(p[3][i]) for p in group], axis=0)
                           for i in range(len(group[0][3]))]
                out = self._fns[name](*stacked)
                self.batched_calls += 1
                bounds = np.cumsum([0] + sizes)
                for k, p in enumerate(group):
                    sl = slice(bounds[k], bounds[k + 1])
                    if isinstance(out, tuple):
                        self._results[p[1]] = tuple(np.asarray(o)[sl] for o in out)
                    else:
                        self._results[p[1]] = np.asarray(out)[sl]
            except BaseException as exc:  # hand the error to every caller of this group
                for p in group:
                    self._results[p[1]] = exc
        self._cv.notify_all()


def run_lockstep(jobs: Sequence[Callable[[Callable[[str], Callable]], np.ndarray]],
                 batched_fns: dict[str, Callable]) -> tuple[list[np.ndarray], int]:
    """Run ``jobs`` concurrently; job ``i`` is called with ``get_fn(name)`` returning its stand-in for
    network function ``name``. Returns (the jobs' results in order, number of batched calls made).
    The first error raised by a job is re-raised after all threads have stopped."""
    batcher = LockstepBatcher(batched_fns, len(jobs))
    results: list = [None] * len(jobs)
    errors: list = [None] * len(jobs)

    def work(i):
        try:
            results[i] = jobs[i](lambda name: batcher.fn(name, i))
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors[i] = exc
        finally:
            batcher.finish()

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e in errors:
        if e is not None:
            raise e
    return results, batcher.batched_calls
