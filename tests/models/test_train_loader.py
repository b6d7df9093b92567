"""Step batches from DataLoader workers: the same as in-process, the same training; a per-run wall-clock
limit; the GPU config's path (corpus pack, worker processes with their own text encoder) on the CPU."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models import train as T  # noqa: E402
from tests.data.conftest import small_clips  # noqa: E402,F401  (fixture)
from tests.models.synthetic import TINY_CONFIG, quiet, synthetic_embed  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def tiny(**train):
    cfg = T.load_config(TINY_CONFIG)
    cfg["train"].update(train)
    return cfg


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return a == b


def test_worker_batches_equal_in_process_batches(data):
    cfg = tiny(coordinator_every=2, batch_size=24)
    maker = T.BatchMaker(cfg, data, synthetic_embed)
    loader = T.LoaderBatches(maker, 5, 60, workers=2, prefetch_factor=2, embed_factory=lambda: synthetic_embed)
    try:
        for s in range(5, 11):
            got = loader(s)
            assert (got["coordinator"] is None) == (s % 2 == 1)
            assert _equal(got, maker.step_batches(s)), f"step {s}"
        with pytest.raises(RuntimeError, match="in order"):
            loader(20)
    finally:
        loader.close()


def test_training_with_workers_equals_training_in_process(data, tmp_path):
    cfg = tiny(max_steps=4, val_every=4, checkpoint_every=4, coordinator_every=2)
    ref = T.train(cfg, tmp_path / "inproc", data=data, embed=synthetic_embed, log=quiet)
    cfg["train"]["workers"] = 2
    got = T.train(cfg, tmp_path / "workers", data=data, embed=synthetic_embed, log=quiet)
    assert got["step"] == ref["step"] == 4
    for key in ("denoiser", "denoiser_train", "coordinator"):
        for name, tensor in ref[key].items():
            assert torch.equal(tensor, got[key][name]), (key, name)


def test_run_minutes_stops_this_run_cleanly(data, tmp_path):
    lines = []
    state = T.train(tiny(max_steps=50), tmp_path, data=data, embed=synthetic_embed, run_minutes=1e-9,
                    state_file=tmp_path / "state.pt", log=lines.append)
    assert state["step"] == 1 and (tmp_path / "last.pt").is_file() and (tmp_path / "state.pt").is_file()
    assert "this run's wall-clock limit" in lines[-1]


@pytest.fixture(scope="module")
def small_pack(small_clips, tmp_path_factory):  # noqa: F811
    """A pack of the small real corpus, every clip in both splits (so val has a style pair too)."""
    from models.data.corpus import INDEX_NAME, clip_arrays
    from models.data.pack import build_pack
    d = tmp_path_factory.mktemp("corpus")
    index = {}
    for lab, clip in small_clips:
        np.savez_compressed(d / f"{lab.id}.npz", labels=json.dumps(lab.to_dict()), **clip_arrays(clip))
        index[lab.id] = {"status": "ok", "labels": lab.to_dict()}
    (d / INDEX_NAME).write_text(json.dumps({"version": "test-1", "clips": index}))
    ids = sorted(index)
    return build_pack(d.parent / "pack.npz", corpus_dir=d, splits={"train": ids, "val": ids}, log=quiet).path


def test_gpu_config_path_three_steps_on_cpu_with_two_workers(small_pack, tmp_path, capsys):
    """models/configs/v3_gpu.json's command on a pack, shrunk to a tiny network and batch: the shipped text
    encoder in each worker, the compact state written at the end, interchangeable with v3_main.json's."""
    try:
        from motionrefit_addon.core.weights import load_manifest
        load_manifest()
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"shipped text encoder not available: {exc}")
    small = ["model.d_model=32", "model.n_layers=1", "model.n_heads=2", "coordinator.d_model=32",
             "coordinator.n_layers=1", "train.batch_size=16", "train.coordinator_batch_size=8",
             "train.max_steps=3", "train.val_size=16", "train.val_every=3", "train.warmup_steps=1",
             "train.coordinator_every=2", "train.threads=1"]
    out, state_file = tmp_path / "run", tmp_path / "state" / "v3.pt"
    state = T.main(["--config", str(REPO / "models/configs/v3_gpu.json"), "--device", "cpu",
                    "--pack", str(small_pack), "--out", str(out), "--state", str(state_file),
                    "--workers", "2", "--run-minutes", "5"] + [a for kv in small for a in ("--set", kv)])
    assert state["step"] == 3 and state_file.is_file()
    printed = capsys.readouterr().out
    assert "from 2 DataLoader worker processes" in printed and "(max_steps)" in printed
    history = state["history"]
    assert history[-1]["batch_size"] == 16 and np.isfinite(history[-1]["val_x0_mse"])
    compact = T.load_checkpoint(state_file)
    main = T.load_config(REPO / "models/configs/v3_main.json")
    for section in ("diffusion", "data"):   # the sections the shrunk model kept: v3_main.json's
        assert T.architecture(compact["config"])[section] == T.architecture(main)[section]
    # the CPU recipe continues from the GPU recipe's compact state (in-process batches, its own train section)
    small[small.index("train.max_steps=3")] = "train.max_steps=4"
    state = T.main(["--config", str(REPO / "models/configs/v3_main.json"), "--device", "cpu", "--pack", str(small_pack),
                    "--out", str(tmp_path / "cpu"), "--state", str(state_file)]
                   + [a for kv in small for a in ("--set", kv)])
    assert state["step"] == 4 and state["history"][-1]["batch_size"] == 16
    assert "continued from the compact state" in capsys.readouterr().out


def test_gpu_config_is_the_v3_main_line_at_a_large_batch():
    gpu = T.load_config(REPO / "models/configs/v3_gpu.json")
    main = T.load_config(REPO / "models/configs/v3_main.json")
    shipped = T.load_config(REPO / "models/configs/v3.json")
    assert T.architecture(gpu) == T.architecture(main) == T.architecture(shipped)
    assert gpu["data"]["triplets"] == main["data"]["triplets"]   # the same recipe (architecture() leaves it out)
    assert gpu["train"]["workers"] >= 8 and gpu["train"]["batch_size"] >= 256
    same = ("max_steps", "max_minutes", "lr_clock", "warmup_steps", "min_lr_fraction", "part_loss_weight",
            "kept_part_loss_weight", "pelvis_loss_weight", "velocity_loss_weight", "cfg_dropout", "coordinator_every")
    assert {k: gpu["train"][k] for k in same} == {k: main["train"][k] for k in same}   # the schedule continues
    assert main["train"]["lr_clock"] == "steps" and main["train"]["max_minutes"] == 0
    assert gpu["sampler"] == main["sampler"] == shipped["sampler"]   # every export ships the same sampler defaults
