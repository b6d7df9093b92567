"""The fuzz harness: run mutated inputs through a reader under a per-case time limit and count
what came out. A case *passes* when the reader returns a clean value or raises one of the
project's own errors; it *fails* when any other exception escapes (a "foreign" exception), when
a returned value holds a non-finite number, or when it runs past the time limit (a "hang",
interrupted with SIGALRM).
"""
from __future__ import annotations

import signal
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np


class CaseTimeout(BaseException):
    """Raised inside a case that ran past its time limit (BaseException: readers must not catch it)."""


@dataclass
class FuzzStats:
    name: str
    check_name: str = "non-finite accepted"
    cases: int = 0
    accepted: int = 0          # the reader returned a value (checked for finiteness)
    refused: int = 0           # the reader raised one of the project's errors
    foreign: int = 0           # any other exception
    non_finite: int = 0        # a value came back with nan/inf in it
    hangs: int = 0             # ran past the time limit
    seconds: float = 0.0
    slowest_s: float = 0.0
    failures: list = field(default_factory=list)    # (case label, what happened), the first few
    messages: dict = field(default_factory=dict)    # error type -> count

    @property
    def failed(self) -> int:
        return self.foreign + self.non_finite + self.hangs

    def summary(self) -> str:
        return (f"fuzz {self.name}: {self.cases} cases in {self.seconds:.1f} s (slowest {self.slowest_s * 1000:.0f} ms): "
                f"{self.accepted} accepted, {self.refused} refused cleanly, {self.foreign} foreign exceptions, "
                f"{self.non_finite} {self.check_name}, {self.hangs} hangs")

    def report(self) -> str:
        lines = [self.summary()] + [f"  {label}: {what}" for label, what in self.failures]
        return "\n".join(lines)


def _alarm(_signum, _frame):
    raise CaseTimeout()


def run_cases(name: str, cases: Iterable[tuple[str, Callable[[], object]]], *, allowed: tuple[type, ...],
              check: Callable[[object], str | None], time_limit: float = 5.0, keep: int = 12,
              check_name: str = "non-finite accepted") -> FuzzStats:
    """Run every ``(label, thunk)``; ``check(value)`` returns a problem description or None
    (counted in ``non_finite``, reported as ``check_name``)."""
    stats = FuzzStats(name, check_name=check_name)
    previous = signal.signal(signal.SIGALRM, _alarm)
    start = time.perf_counter()
    try:
        for label, thunk in cases:
            stats.cases += 1
            t0 = time.perf_counter()
            problem = None
            signal.setitimer(signal.ITIMER_REAL, time_limit)
            try:
                value = thunk()
            except CaseTimeout:
                stats.hangs += 1
                problem = f"hang: still running after {time_limit:g} s"
            except allowed as exc:
                stats.refused += 1
                key = type(exc).__name__
                stats.messages[key] = stats.messages.get(key, 0) + 1
                if not str(exc).strip():
                    stats.foreign += 1
                    problem = f"{key} with an empty message"
            except Exception as exc:  # noqa: BLE001 - counting these is the point
                stats.foreign += 1
                tb = traceback.extract_tb(exc.__traceback__)[-1]
                problem = f"foreign {type(exc).__name__}: {str(exc)[:200]} (at {tb.filename}:{tb.lineno})"
            else:
                stats.accepted += 1
                try:
                    problem = check(value)
                except CaseTimeout:
                    stats.hangs += 1
                    problem = f"hang in the check after {time_limit:g} s"
                else:
                    if problem:
                        stats.non_finite += 1
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            stats.slowest_s = max(stats.slowest_s, time.perf_counter() - t0)
            if problem and len(stats.failures) < keep:
                stats.failures.append((label, problem))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        stats.seconds = time.perf_counter() - start
    return stats


def clip_problem(clip) -> str | None:
    """What is wrong with a Clip a reader returned (non-finite numbers, fps, frames), or None."""
    from motionrefit_addon.core.fk import keypoints

    if clip.num_frames < 1:
        return "accepted a clip with no frames"
    if not (np.isfinite(clip.fps) and 1.0 <= clip.fps <= 1000.0):
        return f"accepted fps {clip.fps}"
    for what, arr in (("rotations", clip.rotations), ("root_positions", clip.root_positions),
                      ("skeleton offsets", clip.skeleton.offsets)):
        if not np.isfinite(arr).all():
            return f"non-finite {what} reached a Clip"
    with np.errstate(all="ignore"):
        kp = keypoints(clip)
    if not np.isfinite(kp).all():
        return "non-finite keypoints after forward kinematics"
    return None
