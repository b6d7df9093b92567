"""Batch editing at library scale: job expansion, local worker processes, a Dask cluster.

``batch JOBS.json`` (see :mod:`motionrefit_addon.cli`) hands its entries here:

* :func:`expand_jobs` turns each entry into :class:`BatchJob` values -- the narrow job interface:
  an input path, an output path, an instruction and a plain dict of edit settings. ``"input"`` may
  be a glob (``"library/walks/*.bvh"``, ``**`` recursive) or a list of paths/globs, ``"instruction"``
  and ``"seed"`` may be lists, and an entry expands to the cross product inputs x instructions x seeds
  (in that order, inputs sorted). ``"output"`` is then a pattern: ``{stem}`` ``{name}`` ``{parent}``
  ``{seed}`` ``{instruction}`` (a file-name slug) ``{index}`` (1-based job number in the entry).
  ``"variations": N`` (1..8) makes each job one batched run of N candidates, seeds ``seed .. seed + N - 1``
  (outputs as ``edit --variations``: one ``.blend`` with N actions, else ``OUT_v1.EXT`` .. ``OUT_vN.EXT``).
* :func:`run_jobs` runs them in this process (``workers=1``), in ``N`` local worker processes
  (each loads the networks once, onnxruntime capped at ``cores // N`` threads), or on a running Dask
  distributed cluster (``cluster=ADDRESS``; inputs, outputs and weights are paths on shared storage).
  Every job gives exactly one :class:`Outcome` (ok / failed / skipped); a worker that dies has its
  jobs run again elsewhere, and outputs are written atomically, so nothing is ever half-written.

Outputs do not depend on how the batch was run: the same seeds give byte-identical files with 1 or
N workers or on a cluster (the onnxruntime thread count does not change the results; tested).

The engine is imported lazily: local batches need only the add-on's runtime (numpy, onnxruntime,
tokenizers); the cluster path needs ``pip install -r requirements/cluster.txt`` (Dask distributed).
"""
from __future__ import annotations

import glob as _glob
import hashlib
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

#: Environment variable naming the Dask scheduler when ``--cluster`` is not given.
CLUSTER_ENV = "MOTIONREFIT_CLUSTER"
#: Environment variable fixing the onnxruntime threads per job (default: cores // workers).
THREADS_ENV = "MOTIONREFIT_THREADS"
#: Most onnxruntime threads one job gets: the networks are small, more threads stop paying off.
MAX_THREADS = 4
#: A job whose worker process died this many times is reported as failed instead of run again.
MAX_WORKER_DEATHS = 3
CLUSTER_REQUIREMENT = "distributed==2026.8.0"
OUTPUT_FIELDS = ("stem", "name", "parent", "seed", "instruction", "index")
_GLOB_CHARS = re.compile(r"[*?\[]")


class BatchError(Exception):
    """A problem with the batch as a whole (no cluster, bad arguments); the CLI exits 1 or 2."""


@dataclass(frozen=True)
class BatchJob:
    """One edit: absolute input and output paths, the instruction, and the edit settings
    (``frames``, ``seed``, ``steps``, ``guidance``, ``coordinator``, ``object``, ``action``,
    ``in_place``, ``clean_feet``, ``keep_root_path``, ``affect``, ``key_tolerance``, ``key_tolerance_cm``,
    ``variations``, ``rig_map``: whatever the job file gave)."""
    index: int                     # 1-based position in the expanded batch
    input: str
    output: str
    instruction: str
    settings: dict = field(default_factory=dict)


@dataclass
class Outcome:
    """What became of one job (or of an entry that did not expand)."""
    index: int
    input: str
    instruction: str
    status: str                    # "ok" | "failed" | "skipped"
    seconds: float = 0.0
    message: str = ""
    output: str = ""
    worker: str = ""               # "pid 1234" locally, the worker's address on a cluster
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


# ----------------------------------------------------------------------------------------------
# Expansion
# ----------------------------------------------------------------------------------------------
def _as_list(value, what: str, label: str) -> list:
    if isinstance(value, list):
        if not value:
            raise ValueError(f"{label}: {what!r} is an empty list")
        return value
    return [value]


def slug(text: str, limit: int = 40) -> str:
    """A file-name-safe form of an instruction: ``"walk like an old man"`` -> ``walk_like_an_old_man``."""
    s = re.sub(r"[^0-9A-Za-z]+", "_", text.strip().lower()).strip("_")
    return s[:limit].rstrip("_") or "edit"


def _resolve(path: str, base: Path) -> Path:
    p = Path(os.path.expanduser(str(path)))
    return p if p.is_absolute() else base / p


def _inputs(spec, base: Path, label: str) -> list[Path]:
    found: list[Path] = []
    for item in _as_list(spec, "input", label):
        if not isinstance(item, str) or not item.strip():
            raise ValueError(f"{label}: 'input' must be a path or glob (text), got {item!r}")
        path = _resolve(item, base)
        if _GLOB_CHARS.search(item):
            matches = sorted(Path(m) for m in _glob.glob(str(path), recursive=True) if Path(m).is_file())
            if not matches:
                raise ValueError(f"{label}: input pattern {item!r} matches no file (looked in {path.parent})")
            found.extend(matches)
        else:
            found.append(path)
    return found


def _seeds(spec, label: str) -> list[int]:
    seeds = []
    for s in _as_list(spec, "seed", label):
        if isinstance(s, bool) or not isinstance(s, (int, float)) or (isinstance(s, float) and not s.is_integer()):
            raise ValueError(f"{label}: seeds must be whole numbers, got {s!r}")
        seeds.append(int(s))
    return seeds


def _output(pattern, src: Path, instruction: str, seed: int, index: int, base: Path, label: str) -> str | None:
    if pattern is None:
        return None
    if not isinstance(pattern, str):
        raise ValueError(f"{label}: 'output' must be a path or pattern (text), got {pattern!r}")
    values = {"stem": src.stem, "name": src.name, "parent": src.parent.name, "seed": seed,
              "instruction": slug(instruction), "index": index}
    try:
        text = pattern.format_map(values)
    except KeyError as exc:
        raise ValueError(f"{label}: output pattern {pattern!r} has an unknown field {{{exc.args[0]}}}; "
                         f"use {', '.join('{' + f + '}' for f in OUTPUT_FIELDS)}") from None
    except (ValueError, IndexError, AttributeError, TypeError) as exc:
        raise ValueError(f"{label}: output pattern {pattern!r} is malformed ({exc}); "
                         f"write braces as {{stem}} etc., or double them for a literal brace") from None
    return str(_resolve(text, base))


def expand_jobs(entries: Sequence, defaults: dict, base: Path,
                allowed_keys: Iterable[str]) -> list[BatchJob | Outcome]:
    """Job-file entries (with ``defaults`` under each) -> one :class:`BatchJob` per edit, in order.

    An entry that cannot be expanded (not an object, unknown key, missing key, a glob matching
    nothing, a bad pattern, an output another job also writes) becomes a failed :class:`Outcome`
    in its place, so one bad entry never stops the rest. Paths are relative to ``base``."""
    allowed = set(allowed_keys)
    out: list[BatchJob | Outcome] = []
    writers: dict[str, int] = {}
    n = 0
    for i, entry in enumerate(entries, 1):
        label = f"entry {i}"
        try:
            if not isinstance(entry, dict):
                raise ValueError(f"{label} is not a JSON object")
            spec = {**defaults, **entry}
            unknown = set(spec) - allowed
            if unknown:
                raise ValueError(f"{label}: unknown key(s) {', '.join(sorted(unknown))} "
                                 f"(known: {', '.join(sorted(allowed))})")
            for key in ("input", "instruction"):
                if key not in spec:
                    raise ValueError(f"{label}: missing {key!r}")
            inputs = _inputs(spec["input"], base, label)
            instructions = _as_list(spec["instruction"], "instruction", label)
            if not all(isinstance(t, str) for t in instructions):
                raise ValueError(f"{label}: instructions must be text")
            seeds = _seeds(spec.get("seed", 0), label)
            settings = {k: v for k, v in spec.items() if k not in ("input", "instruction", "output", "seed")}
            if isinstance(settings.get("rig_map"), str) and settings["rig_map"].lower().endswith(".json"):
                settings["rig_map"] = str(_resolve(settings["rig_map"], base))  # a preset file, like the inputs
            jobs = []
            for src in inputs:
                for text in instructions:
                    for seed in seeds:
                        dst = _output(spec.get("output"), src, text, seed, len(jobs) + 1, base, label)
                        jobs.append((src, text, seed, dst))
        except (ValueError, TypeError, OverflowError, OSError) as exc:   # OverflowError: a seed of 1e400
            entry_d = entry if isinstance(entry, dict) else {}
            n += 1
            out.append(Outcome(n, str(entry_d.get("input", "?")), str(entry_d.get("instruction", "")),
                               "failed", message=_one_line(exc)))
            continue
        for src, text, seed, dst in jobs:
            n += 1
            try:
                target = str(Path(dst if dst is not None else src).resolve()) if (dst or settings.get("in_place")) else None
            except (ValueError, OSError):   # a path the system cannot resolve: validate() reports it
                target = None
            if target is not None and target in writers:
                out.append(Outcome(n, str(src), text, "failed", output=dst or "", message=(
                    f"job {n} writes {target}, which job {writers[target]} writes too (they would overwrite "
                    f"each other): put {{stem}}, {{seed}} or {{instruction}} in the output pattern")))
                continue
            if target is not None:
                writers[target] = n
            out.append(BatchJob(n, str(src), dst, text, {**settings, "seed": seed}))
    return out


def select_part(items: list, part: str | None) -> list:
    """``part="K/N"``: every N-th item starting with the K-th (1-based), for N farm tasks."""
    if not part:
        return items
    try:
        k, n = (int(x) for x in str(part).split("/"))
    except ValueError:
        raise BatchError(f"--part must look like K/N (e.g. 2/8), got {part!r}") from None
    if not (n >= 1 and 1 <= k <= n):
        raise BatchError(f"--part {part}: need 1 <= K <= N")
    return [item for j, item in enumerate(items) if j % n == k - 1]


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ----------------------------------------------------------------------------------------------
# Running one job (the only place that knows the CLI's job type)
# ----------------------------------------------------------------------------------------------
def validate(job: BatchJob) -> str | None:
    """The reason ``job`` cannot run (bad settings, unsupported file type), or ``None``. The settings are
    checked on the fallback defaults here (no weights loaded yet); :func:`execute` builds the job's
    :class:`~motionrefit_addon.core.settings.EditSettings` on the weights' own defaults."""
    from . import jobs
    try:
        _cli_job(job, None)
    except (jobs.UsageError, TypeError, ValueError, OverflowError, OSError) as exc:
        return _one_line(exc)
    return None


def _outputs(job: BatchJob) -> list[Path]:
    """Every file ``job`` writes (its variations' files too; see ``jobs.variation_outputs``)."""
    from . import jobs
    return jobs.variation_outputs(job.output, int(job.settings.get("variations", 1)))


def _cli_job(job: BatchJob, editor):
    """The CLI's job for ``job``: its settings as one EditSettings on ``editor``'s defaults (``None``: the
    fallback defaults), its files checked."""
    from . import jobs
    s = job.settings
    settings = jobs.build_settings(editor, {k: s[k] for k in jobs.SETTING_OPTIONS if k in s}, batch=True)
    return jobs.make_job(job.input, job.instruction, job.output, settings, object=s.get("object"),
                         action=s.get("action"), in_place=s.get("in_place", False),
                         variations=s.get("variations", 1), rig_map=s.get("rig_map"))


def execute(job: BatchJob, editor, worker: str = "", quiet: bool = True) -> Outcome:
    """Run ``job`` with ``editor`` (an :class:`engine.Editor`, or a weights folder/None); never raises
    for a failing edit (the :class:`Outcome` says what went wrong)."""
    from . import jobs
    from .core import engine
    t0 = time.perf_counter()
    try:
        editor = engine.get_editor(editor)
        cjob = _cli_job(job, editor)
    except (jobs.UsageError, engine.EditError, TypeError, ValueError, OverflowError, OSError) as exc:
        return Outcome(job.index, job.input, job.instruction, "failed", time.perf_counter() - t0, _one_line(exc),
                       job.output or "", worker)
    r = jobs.run_job(cjob, editor, quiet)
    return Outcome(job.index, job.input, job.instruction, "ok" if r.ok else "failed", r.seconds, r.message,
                   str(cjob.output), worker, dict(r.stats))


def default_workers() -> int:
    """The machine's cores (those this process may use)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads_per_job(workers: int, cores: int | None = None) -> int:
    """onnxruntime intra-op threads for each of ``workers`` concurrent jobs: ``cores // workers``
    (at least 1, at most :data:`MAX_THREADS`), or ``$MOTIONREFIT_THREADS``."""
    env = os.environ.get(THREADS_ENV)
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise BatchError(f"${THREADS_ENV} must be a whole number of threads, got {env!r}") from None
    cores = default_workers() if cores is None else cores
    return max(1, min(MAX_THREADS, cores // max(1, workers)))


def weights_fingerprint(weights) -> str:
    """sha256 of the weights' manifest.json (which holds every file's sha256): equal fingerprints
    mean the same networks and settings, so the same outputs."""
    from .core import weights as W
    manifest = weights if isinstance(weights, W.Manifest) else W.load_manifest(weights)
    return hashlib.sha256((Path(manifest.folder) / "manifest.json").read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------------
# Local worker processes
# ----------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _blender_scripts_path(path: str) -> bool:
    """``.../bpy/5.0/scripts/modules`` and the like: the paths the bpy wheel adds once imported."""
    parts = Path(path).parts
    return "scripts" in parts and "bpy" in parts[:parts.index("scripts")]


def _worker_init(weights, threads: int, started) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # a parent that imported the bpy wheel hands down Blender's script folders on sys.path, where a
    # second, pure-Python `bpy` package would shadow the wheel's module: drop them (bpy re-adds them)
    if "bpy" not in sys.modules:
        sys.path[:] = [p for p in sys.path if not _blender_scripts_path(p)]
    from .core import engine
    _WORKER["started"] = started
    try:
        _WORKER["editor"] = engine.get_editor(weights, threads=threads)
    except engine.EditError as exc:   # reported per job (every job fails with the same message)
        _WORKER["error"] = _one_line(exc)


def _worker_run(job: BatchJob) -> Outcome:
    started = _WORKER.get("started")
    if started is not None:
        started.put((job.index, os.getpid()))
    if "error" in _WORKER:
        return Outcome(job.index, job.input, job.instruction, "failed", 0.0, _WORKER["error"], job.output or "",
                       f"pid {os.getpid()}")
    return execute(job, _WORKER["editor"], f"pid {os.getpid()}")


def _in_blender_binary() -> bool:
    bpy = sys.modules.get("bpy")
    return bool(bpy is not None and getattr(getattr(bpy, "app", None), "binary_path", ""))


def _run_local(jobs: list[BatchJob], workers: int, weights, on_done: Callable[[Outcome], None]) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")     # no fork: onnxruntime threads / bpy state must not be copied
    threads = threads_per_job(workers)
    pending = {job.index: job for job in jobs}
    deaths: dict[int, int] = {}
    while pending:
        started = ctx.SimpleQueue()
        pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                                   initializer=_worker_init, initargs=(weights, threads, started))
        broken = False
        running: set[int] = set()       # started (a worker said so) and not finished

        def drain() -> None:           # read the pipe often: a full pipe would block the workers
            while not started.empty():
                running.add(started.get()[0])

        try:
            futures = {pool.submit(_worker_run, job): i for i, job in pending.items()}
            remaining = set(futures)
            while remaining:
                done, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                drain()
                for fut in done:
                    i = futures[fut]
                    try:
                        outcome = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    pending.pop(i, None)
                    running.discard(i)
                    on_done(outcome)
                if broken:
                    break
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True, cancel_futures=True)
        if broken:
            # the jobs that had started and never finished were on the process that died (or beside it)
            drain()
            for i in sorted(running & set(pending)):
                deaths[i] = deaths.get(i, 0) + 1
                if deaths[i] >= MAX_WORKER_DEATHS:
                    job = pending.pop(i)
                    on_done(Outcome(i, job.input, job.instruction, "failed", 0.0,
                                    f"its worker process died {deaths[i]} times running it (out of memory or a "
                                    f"crash in a native library); try it alone with `edit`", job.output or ""))
        started.close()


# ----------------------------------------------------------------------------------------------
# A Dask distributed cluster
# ----------------------------------------------------------------------------------------------
def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise BatchError(
            f"--cluster needs Dask distributed, which is not installed in this Python ({sys.executable}): "
            f"`{Path(sys.executable).name} -m pip install -r requirements/cluster.txt` (or "
            f"`pip install {CLUSTER_REQUIREMENT}`), on this machine and on every worker") from None
    return distributed


def _host(address: str) -> str:
    """``tcp://10.0.0.5:40123`` -> ``10.0.0.5``."""
    return address.split("://", 1)[-1].rsplit(":", 1)[0]


def _cluster_threads(slots_per_host: dict) -> int:
    """onnxruntime threads for a job on this worker: the host's cores shared by every job slot
    (worker threads) the cluster has on the same host."""
    try:
        from distributed import get_worker
        worker = get_worker()
        slots = slots_per_host.get(_host(worker.address), worker.state.nthreads)
    except Exception:  # noqa: BLE001 - not on a worker: one job at a time
        slots = 1
    return threads_per_job(slots)


def _cluster_probe(weights) -> dict:
    """Run on each worker: can it import the add-on and open the same weights?"""
    out = {"pid": os.getpid(), "python": sys.version.split()[0]}
    try:
        out["fingerprint"] = weights_fingerprint(weights)
    except Exception as exc:  # noqa: BLE001 - reported to the client
        out["error"] = _one_line(exc)
    return out


def _cluster_run(job: BatchJob, weights, fingerprint: str, slots_per_host: dict) -> Outcome:
    """A cluster task: the worker process keeps its Editor between jobs (engine.get_editor caches it)."""
    from .core import engine
    try:
        from distributed import get_worker
        where = get_worker().address
    except Exception:  # noqa: BLE001
        where = f"pid {os.getpid()}"
    try:
        editor = engine.get_editor(weights, threads=_cluster_threads(slots_per_host))
        mine = weights_fingerprint(editor.manifest)
    except engine.EditError as exc:
        return Outcome(job.index, job.input, job.instruction, "failed", 0.0, f"on {where}: {_one_line(exc)}",
                       job.output or "", where)
    if mine != fingerprint:
        return Outcome(job.index, job.input, job.instruction, "failed", 0.0,
                       f"worker {where} has other weights than this machine ({editor.manifest.folder}); install "
                       f"the same release on every worker, or pass --weights DIR on shared storage",
                       job.output or "", where)
    return execute(job, editor, where)


def _open_client(distributed, address: str, timeout: float):
    try:
        if address.endswith(".json") and Path(address).is_file():
            return distributed.Client(scheduler_file=address, timeout=timeout)
        return distributed.Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"no Dask scheduler answers at {address!r} ({_one_line(exc)}): start one with "
                         f"`dask scheduler` and workers with `dask worker ADDRESS --nthreads 1`, or leave out "
                         f"--cluster/${CLUSTER_ENV} to use this machine's cores") from None


def _run_cluster(jobs: list[BatchJob], address: str, weights, on_done: Callable[[Outcome], None],
                 timeout: float = 30.0) -> None:
    distributed = _import_distributed()
    client = _open_client(distributed, address, timeout)
    try:
        if not client.scheduler_info().get("workers"):
            client.wait_for_workers(1, timeout=timeout)
        workers = client.scheduler_info().get("workers", {})
        slots_per_host: dict[str, int] = {}
        for addr, info in workers.items():
            slots_per_host[_host(addr)] = slots_per_host.get(_host(addr), 0) + int(info.get("nthreads", 1))
        try:
            fingerprint = weights_fingerprint(weights)
        except Exception as exc:  # noqa: BLE001 - the weights folder given here does not load
            raise BatchError(f"the weights do not load here: {_one_line(exc)}") from None
        try:
            probes = client.run(_cluster_probe, weights)
        except Exception as exc:  # noqa: BLE001 - e.g. the workers cannot import motionrefit_addon
            raise BatchError(f"the cluster's workers cannot run MotionReFit ({_one_line(exc)}): install the add-on "
                             f"package on every worker (or put the repository on their PYTHONPATH)") from None
        for addr, probe in probes.items():
            if "error" in probe:
                raise BatchError(f"worker {addr} cannot open the weights: {probe['error']}")
        others = sorted(addr for addr, probe in probes.items() if probe["fingerprint"] != fingerprint)
        if others:
            raise BatchError(f"worker(s) {', '.join(others)} have other weights than this machine, so their outputs "
                             f"would differ: install the same release on every worker, or pass --weights DIR on "
                             f"shared storage")
        token = hashlib.sha256(f"{time.time_ns()} {os.getpid()}".encode()).hexdigest()[:10]
        futures = {client.submit(_cluster_run, job, weights, fingerprint, slots_per_host, pure=False,
                                 key=f"motionrefit-{token}-{job.index}"): job for job in jobs}
        try:
            for fut in distributed.as_completed(futures):
                job = futures[fut]
                try:
                    outcome = fut.result()
                except distributed.KilledWorker as exc:
                    outcome = Outcome(job.index, job.input, job.instruction, "failed", 0.0,
                                      f"the workers running it died too often ({_one_line(exc)}); try it alone "
                                      f"with `edit`", job.output or "")
                except Exception as exc:  # noqa: BLE001 - a task that raised: report it, keep going
                    outcome = Outcome(job.index, job.input, job.instruction, "failed", 0.0,
                                      f"unexpected {type(exc).__name__}: {_one_line(exc)}", job.output or "")
                on_done(outcome)
        except BaseException:
            client.cancel(list(futures))
            raise
    finally:
        client.close()


class LoopbackCluster:
    """A Dask scheduler and ``workers`` workers as separate processes, listening on 127.0.0.1 only
    (dashboards included), for tests and the batch benchmark; ``close()`` (or ``with``) ends them.

    ``address`` is the scheduler's ``tcp://127.0.0.1:PORT``, ``scheduler_file`` its JSON file,
    ``worker_address`` maps each worker process's pid to its address. Workers get ``pythonpath``
    (plus the folder Dask itself was imported from) so they import the same code as this process."""

    def __init__(self, folder: str | Path, workers: int = 2, *, pythonpath: Sequence[str] = (),
                 timeout: float = 90.0):
        import subprocess
        distributed = _import_distributed()
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.scheduler_file = folder / "scheduler.json"
        site = str(Path(distributed.__file__).resolve().parents[1])
        inherited = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        self.env = dict(os.environ, OMP_NUM_THREADS="1",
                        PYTHONPATH=os.pathsep.join([*map(str, pythonpath), site, *inherited]))
        self._subprocess = subprocess
        self.log_path = folder / "cluster.log"
        self.log = open(self.log_path, "w")
        self.workers: list = []
        self.scheduler = self._start("distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                                     "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                                     str(self.scheduler_file))
        try:
            deadline = time.monotonic() + timeout
            while not self.scheduler_file.exists():
                if time.monotonic() > deadline or self.scheduler.poll() is not None:
                    raise BatchError(f"the Dask scheduler did not start; see {self.log_path}")
                time.sleep(0.1)
            self.workers = [self._start("distributed.cli.dask_worker", "--scheduler-file", str(self.scheduler_file),
                                        "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0",
                                        "--nthreads", "1", "--no-nanny", "--memory-limit", "0",
                                        "--death-timeout", "60") for _ in range(workers)]
            with distributed.Client(scheduler_file=str(self.scheduler_file), timeout=timeout) as client:
                client.wait_for_workers(workers, timeout=timeout)
                self.address = client.scheduler.address
                by_pid = {pid: addr for addr, pid in client.run(os.getpid).items()}
            self.worker_address = {proc.pid: by_pid[proc.pid] for proc in self.workers}
        except BaseException:
            self.close()
            raise

    def _start(self, module: str, *args: str):
        return self._subprocess.Popen([sys.executable, "-m", module, *args], env=self.env, stdout=self.log,
                                      stderr=self._subprocess.STDOUT, start_new_session=True)

    def close(self) -> None:
        procs = self.workers + [self.scheduler]
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except self._subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        self.log.close()

    def __enter__(self) -> "LoopbackCluster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# The batch
# ----------------------------------------------------------------------------------------------
class Progress:
    """One line per finished job on stderr: done / failed / skipped / remaining, clips per minute, ETA."""

    def __init__(self, total: int, quiet: bool = False, stream=None, label_total: int | None = None):
        self.total, self.quiet = total, quiet
        self.label_total = label_total or total     # jobs in the whole file (more than total with --part)
        self.stream = stream if stream is not None else sys.stderr
        self.done = self.failed = self.skipped = 0
        self.t0 = time.perf_counter()

    def rate(self) -> float:
        """Edited clips per minute so far."""
        elapsed = time.perf_counter() - self.t0
        return 60.0 * self.done / elapsed if elapsed > 0 else 0.0

    def update(self, outcome: Outcome) -> None:
        if outcome.status == "ok":
            self.done += 1
        elif outcome.status == "skipped":
            self.skipped += 1
        else:
            self.failed += 1
        if self.quiet:
            return
        remaining = self.total - self.done - self.failed - self.skipped
        elapsed = time.perf_counter() - self.t0
        ran = self.done + self.failed
        eta = f"{_duration(elapsed / ran * remaining)}" if ran and remaining else "-"
        status = "ok" if outcome.ok else outcome.status.upper()
        print(f"job {outcome.index}/{self.label_total}: {status} {outcome.message}", file=self.stream)
        print(f"  [{self.done} done, {self.failed} failed, {self.skipped} skipped, {remaining} remaining] "
              f"{self.rate():.1f} clips/min, ETA {eta}", file=self.stream, flush=True)


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run_jobs(items: list[BatchJob | Outcome], *, workers: int | None = None, cluster: str | None = None,
             weights=None, skip_existing: bool = False, quiet: bool = False,
             progress: Progress | None = None) -> list[Outcome]:
    """Run the expanded batch; returns one :class:`Outcome` per item, ordered by job index.

    ``cluster``: a Dask scheduler address (``tcp://host:8786``) or scheduler-file path; otherwise
    ``workers`` local processes (default :func:`default_workers`; 1 runs in this process)."""
    progress = progress or Progress(len(items), quiet)
    results: dict[int, Outcome] = {}

    def done(outcome: Outcome) -> None:
        if outcome.index in results:     # never happens: a job has exactly one outcome
            raise RuntimeError(f"job {outcome.index} reported twice")
        results[outcome.index] = outcome
        progress.update(outcome)

    runnable: list[BatchJob] = []
    for item in items:
        if isinstance(item, Outcome):
            done(item)
            continue
        reason = validate(item)
        if reason is not None:
            done(Outcome(item.index, item.input, item.instruction, "failed", 0.0, reason, item.output or ""))
        elif skip_existing and item.output and not item.settings.get("in_place") and all(
                p.exists() for p in _outputs(item)):
            done(Outcome(item.index, item.input, item.instruction, "skipped", 0.0,
                         f"{item.output} exists (--skip-existing)", item.output))
        else:
            runnable.append(item)

    if runnable:
        if cluster:
            _run_cluster(runnable, cluster, weights, done)
        else:
            if workers is None:   # inside the Blender binary: its own process (see below)
                workers = 1 if _in_blender_binary() else default_workers()
            n = int(workers)
            if n < 1:
                raise BatchError(f"--workers must be at least 1, got {n}")
            if n > 1 and _in_blender_binary():
                raise BatchError("inside Blender, batch runs in Blender's own process: use --workers 1 (let the "
                                 "farm run one task per core, e.g. with --part K/N), or run `python -m "
                                 "motionrefit_addon batch` with the bpy module for local worker processes")
            n = min(n, len(runnable))
            if n > 1:   # a weights folder without a readable manifest fails every job here, before N processes start
                try:
                    weights_fingerprint(weights)
                except Exception as exc:  # noqa: BLE001 - WeightsError, OSError: reported per job
                    n, weights_error = 0, _one_line(exc)
            if n == 0:
                for job in runnable:
                    done(Outcome(job.index, job.input, job.instruction, "failed", 0.0, weights_error, job.output or ""))
            elif n == 1:
                from .core import engine
                try:
                    editor = engine.get_editor(weights, threads=threads_per_job(1))
                except engine.EditError as exc:
                    editor, error = None, _one_line(exc)
                for job in runnable:
                    done(execute(job, editor, f"pid {os.getpid()}", quiet=quiet) if editor is not None else
                         Outcome(job.index, job.input, job.instruction, "failed", 0.0, error, job.output or ""))
            else:
                _run_local(runnable, n, weights, done)
    return [results[k] for k in sorted(results)]


def summary_table(outcomes: list[Outcome]) -> str:
    rows = [("#", "input", "instruction", "status", "seconds", "result")]
    for r in outcomes:
        text = r.instruction if len(r.instruction) <= 32 else r.instruction[:31] + "\u2026"
        status = "ok" if r.ok else r.status.upper()
        rows.append((str(r.index), Path(r.input).name, text, status, f"{r.seconds:.2f}", r.message))
    widths = [max(len(row[c]) for row in rows) for c in range(5)]
    lines = []
    for k, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(widths[c]) for c, cell in enumerate(row[:5])) + "  " + row[5])
        if k == 0:
            lines.append("  ".join("-" * w for w in widths) + "  " + "-" * 6)
    return "\n".join(lines)


def add_arguments(p) -> None:
    """The batch subcommand's scale-out options (added to the CLI's ``batch`` parser)."""
    p.add_argument("--workers", "-j", type=int, default=None, metavar="N",
                   help="local worker processes, each with the networks loaded once (default: the machine's "
                        "cores; 1 runs in this process)")
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help=f"run on a Dask distributed cluster: the scheduler's address (tcp://HOST:8786) or its "
                        f"scheduler file; default ${CLUSTER_ENV}, else local workers. Paths must be valid on the "
                        f"workers (shared storage)")
    p.add_argument("--skip-existing", action="store_true",
                   help="skip jobs whose output already exists (resume an interrupted pass; in-place jobs always run)")
    p.add_argument("--part", default=None, metavar="K/N",
                   help="run only every N-th job starting with the K-th (one of N farm tasks over the same file)")


def run_batch_command(entries: list, defaults: dict, base: Path, allowed_keys: Iterable[str], args) -> int:
    """``batch``: expand, run, print the summary table; exit code 0 if every job succeeded or was skipped."""
    expanded = expand_jobs(entries, defaults, base, allowed_keys)
    items = select_part(expanded, getattr(args, "part", None))
    cluster = getattr(args, "cluster", None) or os.environ.get(CLUSTER_ENV) or None
    if not args.quiet:
        n = args.workers or (1 if _in_blender_binary() else default_workers())
        where = f"the Dask cluster at {cluster}" if cluster else f"{min(n, max(len(items), 1))} local worker(s)"
        print(f"batch: {len(items)} job(s) on {where}", file=sys.stderr)
    outcomes = run_jobs(items, workers=args.workers, cluster=cluster, weights=args.weights,
                        skip_existing=args.skip_existing, quiet=args.quiet,
                        progress=Progress(len(items), args.quiet, label_total=len(expanded)))
    print(summary_table(outcomes))
    ok = sum(o.ok for o in outcomes)
    skipped = sum(o.status == "skipped" for o in outcomes)
    failed = len(outcomes) - ok - skipped
    tail = f", {skipped} skipped (output exists)" if skipped else ""
    print(f"{ok} of {len(outcomes)} job(s) succeeded{tail}")
    return 1 if failed else 0
