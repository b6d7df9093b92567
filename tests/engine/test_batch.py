"""Batch at library scale (motionrefit_addon/batch.py): job expansion (globs, output patterns, seed and
instruction lists), --skip-existing, --part, the worker count and its thread cap, local worker processes
(byte-identical outputs, a worker killed mid-batch), and the Dask cluster path on a loopback cluster
this module starts itself (scheduler and two workers as separate processes)."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from motionrefit_addon import batch as B
from motionrefit_addon.cli import JOB_KEYS, run
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.bvh import write_bvh
from motionrefit_addon.io.npz import write_npz

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """A small mocap library: two walks as BVH (SMPL-X tree) and one as .npz, 3 s at 30 fps."""
    d = tmp_path_factory.mktemp("library")
    (d / "walks").mkdir()
    write_bvh(walk_clip(3.0, 30.0), d / "walks" / "walk_a.bvh")
    write_bvh(walk_clip(3.0, 24.0), d / "walks" / "walk_b.bvh")
    write_npz(walk_clip(3.0, 30.0), d / "walks" / "walk_c.npz")
    return d


def _digests(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _jobfile(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def _library_jobs(library: Path, out: str) -> dict:
    """12 jobs over the library: 2 BVHs x 2 instructions x 2 seeds (.usda / .usdc / .bvh outputs) + 4 more."""
    return {"defaults": {"steps": 2},
            "jobs": [{"input": str(library / "walks" / "*.bvh"), "instruction": ["walk like an old man", "wave"],
                      "seed": [0, 7], "output": out + "/{stem}_{instruction}_s{seed}.usda"},
                     {"input": str(library / "walks" / "walk_a.bvh"), "instruction": "raise the left arm",
                      "seed": [1, 2], "output": out + "/{stem}_s{seed}.usdc"},
                     {"input": str(library / "walks" / "walk_b.bvh"), "instruction": "kick", "seed": [3, 4],
                      "output": out + "/{stem}_s{seed}.bvh", "frames": [10, 50]}]}


# ------------------------------------------------------------------------------------ expansion
def test_expansion_globs_lists_and_output_patterns(library, tmp_path):
    entries = [{"input": "walks/*.bvh", "instruction": ["walk like an old man", "Wave!"], "seed": [0, 1, 2],
                "output": "out/{parent}/{stem}_{instruction}_s{seed}_{index}.usdc"},
               {"input": ["walks/walk_c.npz", "walks/walk_?.bvh"], "instruction": "kick",
                "output": "out/{name}.bvh", "keep_root_path": True}]
    items = B.expand_jobs(entries, {"steps": 3}, library, JOB_KEYS)
    assert all(isinstance(j, B.BatchJob) for j in items) and len(items) == 2 * 2 * 3 + 3
    assert [j.index for j in items] == list(range(1, 16))
    first = items[0]
    assert first.input == str(library / "walks" / "walk_a.bvh")
    assert first.output == str(library / "out" / "walks" / "walk_a_walk_like_an_old_man_s0_1.usdc")
    assert first.settings == {"steps": 3, "seed": 0}
    # inputs sorted, then instructions, then seeds (the cross product in that order)
    assert [(Path(j.input).name, j.instruction, j.settings["seed"]) for j in items[:7]] == [
        ("walk_a.bvh", "walk like an old man", 0), ("walk_a.bvh", "walk like an old man", 1),
        ("walk_a.bvh", "walk like an old man", 2), ("walk_a.bvh", "Wave!", 0), ("walk_a.bvh", "Wave!", 1),
        ("walk_a.bvh", "Wave!", 2), ("walk_b.bvh", "walk like an old man", 0)]
    assert Path(items[5].output).name == "walk_a_wave_s2_6.usdc"
    assert [Path(j.output).name for j in items[12:]] == ["walk_c.npz.bvh", "walk_a.bvh.bvh", "walk_b.bvh.bvh"]
    assert items[12].settings == {"steps": 3, "keep_root_path": True, "seed": 0}


@pytest.mark.parametrize("entry, needle", [
    ({"input": "walks/*.fbx", "instruction": "wave", "output": "{stem}.bvh"}, "matches no file"),
    ({"input": "walks/*.bvh", "instruction": "wave", "output": "{stem}_{take}.bvh"}, "unknown field {take}"),
    ({"input": "walks/*.bvh", "instruction": "wave", "output": "{stem.bvh"}, "malformed"),
    ({"input": "walks/*.bvh", "instruction": "wave", "output": "{seed.real.x}.bvh"}, "malformed"),
    ({"input": "walks/*.bvh", "instruction": "wave", "seed": [1, 2.5], "output": "{stem}.bvh"}, "whole numbers"),
    ({"input": "walks/*.bvh", "instruction": "wave", "seed": float("inf"), "output": "{stem}.bvh"}, "whole numbers"),
    ({"input": "walks/*.bvh", "instruction": [], "output": "{stem}.bvh"}, "empty list"),
    ({"input": "walks/*.bvh", "instruction": "wave", "output": "x.bvh", "colour": "red"}, "unknown key(s) colour"),
    ({"instruction": "wave", "output": "x.bvh"}, "missing 'input'"),
    ("walk.bvh", "not a JSON object"),
])
def test_expansion_errors_fail_their_entry_only(library, entry, needle):
    good = {"input": "walks/walk_a.bvh", "instruction": "wave", "output": "good.bvh"}
    items = B.expand_jobs([entry, good], {}, library, JOB_KEYS)
    assert isinstance(items[0], B.Outcome) and items[0].status == "failed"
    assert needle in items[0].message, items[0].message
    assert isinstance(items[-1], B.BatchJob) and items[-1].output == str(library / "good.bvh")


def test_expansion_refuses_two_jobs_writing_one_file(library):
    items = B.expand_jobs([{"input": "walks/*.bvh", "instruction": "wave", "seed": [0, 1], "output": "{stem}.bvh"}],
                          {}, library, JOB_KEYS)
    assert [type(i).__name__ for i in items] == ["BatchJob", "Outcome", "BatchJob", "Outcome"]
    assert "which job 1 writes too" in items[1].message and "{seed}" in items[1].message


def test_part_splits_the_batch_for_farm_tasks():
    items = list(range(10))
    parts = [B.select_part(items, f"{k}/3") for k in (1, 2, 3)]
    assert parts == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    for bad in ("0/3", "4/3", "two", "1/0"):
        with pytest.raises(B.BatchError):
            B.select_part(items, bad)


def test_part_runs_its_share_of_the_file(library, tmp_path, tiny_weights, capsys):
    jobs = _jobfile(tmp_path / "jobs.json", {"defaults": {"steps": 1}, "jobs": [
        {"input": str(library / "walks" / "walk_a.bvh"), "instruction": "wave", "seed": [0, 1, 2, 3, 4],
         "output": "out/{stem}_s{seed}.bvh"}]})
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "1", "--part", "2/2"]) == 0
    captured = capsys.readouterr()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["walk_a_s1.bvh", "walk_a_s3.bvh"]
    assert "job 2/5: ok" in captured.err and "job 4/5: ok" in captured.err
    assert "2 of 2 job(s) succeeded" in captured.out
    assert run(["batch", jobs, "--part", "3/2"]) == 1
    assert "need 1 <= K <= N" in capsys.readouterr().err


def test_worker_count_and_thread_cap(monkeypatch):
    monkeypatch.delenv(B.THREADS_ENV, raising=False)
    assert B.default_workers() == len(os.sched_getaffinity(0))
    assert B.threads_per_job(1, cores=2) == 2 and B.threads_per_job(2, cores=2) == 1
    assert B.threads_per_job(3, cores=2) == 1 and B.threads_per_job(4, cores=16) == 4
    assert B.threads_per_job(1, cores=64) == B.MAX_THREADS
    monkeypatch.setenv(B.THREADS_ENV, "3")
    assert B.threads_per_job(8, cores=2) == 3


# ------------------------------------------------------------------------------- local workers
def test_skip_existing_resumes_a_pass(library, tmp_path, tiny_weights, capsys):
    jobs = _jobfile(tmp_path / "jobs.json", {"defaults": {"steps": 1}, "jobs": [
        {"input": str(library / "walks" / "*.bvh"), "instruction": "wave", "output": "out/{stem}.bvh"}]})
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "1", "-q"]) == 0
    first = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out").iterdir()}
    assert sorted(first) == ["walk_a.bvh", "walk_b.bvh"]
    (tmp_path / "out" / "walk_b.bvh").unlink()            # as if the pass had been interrupted
    capsys.readouterr()
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "1", "-q", "--skip-existing"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "out" / "walk_a.bvh").stat().st_mtime_ns == first["walk_a.bvh"]   # not rewritten
    assert (tmp_path / "out" / "walk_b.bvh").is_file()
    assert "SKIPPED" in out and "exists (--skip-existing)" in out
    assert "1 of 2 job(s) succeeded, 1 skipped (output exists)" in out
    # without --skip-existing both run again
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "1", "-q"]) == 0
    assert "2 of 2 job(s) succeeded" in capsys.readouterr().out


def test_workers_give_byte_identical_outputs_and_report_per_job(library, tmp_path, tiny_weights, capsys):
    digests = {}
    for n in (1, 2):
        jobs = _jobfile(tmp_path / f"jobs{n}.json", _library_jobs(library, f"out{n}"))
        rc = run(["batch", jobs, "--weights", tiny_weights, "--workers", str(n)])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        assert "12 of 12 job(s) succeeded" in captured.out
        assert f"batch: 12 job(s) on {n} local worker(s)" in captured.err
        assert "[12 done, 0 failed, 0 skipped, 0 remaining]" in captured.err and "clips/min, ETA" in captured.err
        digests[n] = _digests(tmp_path / f"out{n}")
    assert len(digests[1]) == 12
    assert digests[1] == digests[2]


def test_local_workers_are_separate_processes_and_survive_a_killed_worker(library, tmp_path, tiny_weights):
    items = B.expand_jobs(_library_jobs(library, "ref")["jobs"], {"steps": 2}, tmp_path, JOB_KEYS)
    reference = B.run_jobs(items, workers=1, weights=tiny_weights, quiet=True)
    assert all(o.ok for o in reference) and {o.worker for o in reference} == {f"pid {os.getpid()}"}

    class KillFirstWorker(B.Progress):
        killed = None

        def update(self, outcome):
            super().update(outcome)
            if self.killed is None:        # SIGKILL the process that ran the first job, mid-batch
                self.killed = int(outcome.worker.split()[1])
                os.kill(self.killed, signal.SIGKILL)

    items = B.expand_jobs(_library_jobs(library, "two")["jobs"], {"steps": 2}, tmp_path, JOB_KEYS)
    progress = KillFirstWorker(len(items), quiet=True)
    outcomes = B.run_jobs(items, workers=2, weights=tiny_weights, progress=progress)
    assert [o.index for o in outcomes] == list(range(1, 13)) and all(o.ok for o in outcomes), outcomes
    pids = {int(o.worker.split()[1]) for o in outcomes}
    assert os.getpid() not in pids and progress.killed in pids and len(pids) >= 3   # a new pool after the kill
    assert _digests(tmp_path / "two") == _digests(tmp_path / "ref")


def test_failures_in_workers_are_reported_per_job(library, tmp_path, tiny_weights, capsys):
    jobs = _jobfile(tmp_path / "jobs.json", {"defaults": {"steps": 1}, "jobs": [
        {"input": str(library / "walks" / "walk_a.bvh"), "instruction": "wave", "output": "a.bvh"},
        {"input": str(library / "walks" / "missing.bvh"), "instruction": "wave", "output": "b.bvh"},
        {"input": str(library / "walks" / "walk_a.bvh"), "instruction": "wave", "output": "c.txt"},
        {"input": str(library / "walks" / "walk_b.bvh"), "instruction": "wave", "output": "d.bvh",
         "frames": [500, 600]}]})
    assert run(["batch", jobs, "--weights", tiny_weights, "--workers", "2", "-q"]) == 1
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line[:1].isdigit() and "succeeded" not in line]
    assert [("ok" if "  ok  " in r else "FAILED") for r in rows] == ["ok", "FAILED", "FAILED", "FAILED"]
    assert "no such file" in rows[1] and "unsupported type" in rows[2] and "outside the clip" in rows[3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bvh", "jobs.json"]


def test_cluster_without_dask_says_how_to_install(tmp_path, library):
    jobs = _jobfile(tmp_path / "jobs.json", [{"input": str(library / "walks" / "walk_a.bvh"),
                                               "instruction": "wave", "output": "a.bvh"}])
    code = ("import sys; sys.modules['distributed'] = None\n"
            "from motionrefit_addon.cli import run\n"
            f"sys.exit(run(['batch', {str(jobs)!r}, '--cluster', 'tcp://127.0.0.1:1', '-q']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 1, proc.stderr
    assert "needs Dask distributed" in proc.stderr and "requirements/cluster.txt" in proc.stderr


# ------------------------------------------------------------------------------------ cluster
@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    pytest.importorskip("distributed", reason="the cluster path needs requirements/cluster.txt (make venv installs it)")
    c = B.LoopbackCluster(tmp_path_factory.mktemp("dask"), 2, pythonpath=[str(REPO)])
    yield c
    c.close()


def test_cluster_outputs_equal_local_ones(library, tmp_path, tiny_weights, cluster, capsys):
    assert cluster.address.startswith("tcp://127.0.0.1:")
    for name, extra in (("local", ["--workers", "1"]), ("cluster", ["--cluster", cluster.address])):
        jobs = _jobfile(tmp_path / f"{name}.json", _library_jobs(library, name))
        assert run(["batch", jobs, "--weights", tiny_weights, *extra]) == 0
        captured = capsys.readouterr()
        assert "12 of 12 job(s) succeeded" in captured.out, captured.out + captured.err
    assert f"on the Dask cluster at {cluster.address}" in captured.err
    assert _digests(tmp_path / "cluster") == _digests(tmp_path / "local")
    # the environment variable picks the cluster too, and --skip-existing works there
    os.environ[B.CLUSTER_ENV] = str(cluster.scheduler_file)
    try:
        assert run(["batch", tmp_path / "cluster.json", "--weights", tiny_weights, "--skip-existing", "-q"]) == 0
    finally:
        del os.environ[B.CLUSTER_ENV]
    assert "0 of 12 job(s) succeeded, 12 skipped" in capsys.readouterr().out


def test_cluster_worker_killed_mid_batch_every_job_completes_once(library, tmp_path, tiny_weights, cluster):
    """Last in this module: it leaves the cluster with one worker."""
    reference = tmp_path / "ref"
    items = B.expand_jobs(_library_jobs(library, "ref")["jobs"], {"steps": 2}, tmp_path, JOB_KEYS)
    assert all(o.ok for o in B.run_jobs(items, workers=1, weights=tiny_weights, quiet=True))
    victim = cluster.workers[0]

    class KillAWorker(B.Progress):
        killed_at = None

        def update(self, outcome):
            super().update(outcome)
            if self.killed_at is None:
                self.killed_at = self.done
                os.kill(victim.pid, signal.SIGKILL)

    items = B.expand_jobs(_library_jobs(library, "killed")["jobs"], {"steps": 2}, tmp_path, JOB_KEYS)
    progress = KillAWorker(len(items), quiet=True)
    outcomes = B.run_jobs(items, cluster=cluster.address, weights=tiny_weights, progress=progress)
    assert victim.wait(timeout=10) == -signal.SIGKILL and progress.killed_at == 1
    assert [o.index for o in outcomes] == list(range(1, 13)) and all(o.ok for o in outcomes), outcomes
    assert progress.done == 12 and progress.failed == 0        # each job reported exactly once
    # only what the victim finished before it died carries its address; the rest ran on the survivor
    assert sum(o.worker == cluster.worker_address[victim.pid] for o in outcomes) <= progress.killed_at
    assert {o.worker for o in outcomes} <= set(cluster.worker_address.values())
    visible = {k: v for k, v in _digests(tmp_path / "killed").items() if not Path(k).name.startswith(".")}
    assert visible == _digests(reference)
