"""Training: loss goes down, the coordinator learns, resume is exact, wall-clock stop, DDP (2 gloo ranks)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models import train as T  # noqa: E402
from models.text_cache import InstructionEmbeddings  # noqa: E402
from tests.models.synthetic import TINY_CONFIG as TINY, quiet, synthetic_embed  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def tiny(**train):
    cfg = T.load_config(TINY)
    cfg["train"].update(train)
    return cfg


@pytest.fixture(scope="module")
def tiny_run(data, tmp_path_factory):
    """80 steps of the tiny config on synthetic data: (validation before training, final state, out dir)."""
    out = tmp_path_factory.mktemp("tiny_run")
    cfg = tiny(max_steps=80, val_every=80, checkpoint_every=80)
    before = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu")).validate()
    state = T.train(cfg, out, data=data, embed=synthetic_embed, log=quiet)
    return before, state, out


def test_loss_decreases_and_coordinator_beats_chance(data, tiny_run):
    before, state, out = tiny_run
    after = state["history"][-1]
    assert state["step"] == 80
    assert after["val_x0_mse"] < 0.25 * before["val_x0_mse"]
    assert after["val_x0_mse_ema"] < 0.5 * before["val_x0_mse_ema"]
    assert before["val_coord_acc"] <= 0.6
    assert after["val_coord_acc"] >= 0.8                     # held-out windows, chance is 0.5
    train_losses = [h["loss"] for h in state["history"] if "loss" in h]
    assert np.mean(train_losses[-3:]) < 0.5 * np.mean(train_losses[:2])
    assert (out / "loss.png").stat().st_size > 1000
    assert len((out / "log.jsonl").read_text().splitlines()) == len(state["history"])
    ck = T.load_checkpoint(out / "last.pt")
    assert set(ck) >= {"config", "denoiser", "coordinator", "normalizer", "step", "optimizer", "rng"}
    assert set(ck["config"]) == {"model", "coordinator", "diffusion", "data", "train", "sampler"}
    assert ck["normalizer"] == data.normalizer.to_dict()
    model = T.load_trained(out / "last.pt")
    assert model.step == 80 and model.prediction == "x0" and model.coordinator is not None
    for name, tensor in model.denoiser.state_dict().items():
        assert torch.equal(tensor, state["denoiser"][name])


def test_trained_model_follows_the_instruction_through_the_sampler(tiny_run):
    """End to end: the shipped sampler with the trained tiny model raises the left wrist for
    "raise the left arm" (and not for the other instructions); guidance strengthens the edit."""
    from models.networks import numpy_denoise_fn
    from motionrefit_addon.core.sampler import edit_keypoints
    from motionrefit_addon.core.settings import EditSettings
    from motionrefit_addon.core.skeleton import KEYPOINT_NAMES
    from tests.models.synthetic import INSTRUCTIONS, synthetic_sequence

    model = T.load_trained(tiny_run[2] / "last.pt")
    fn = numpy_denoise_fn(model.denoiser)
    seq = synthetic_sequence(44, seed=11)
    wrist = KEYPOINT_NAMES.index("left_wrist")

    def wrist_height(instruction, guidance):
        out = edit_keypoints(seq, synthetic_embed([instruction])[0], fn, None, model.normalizer, EditSettings(seed=0, steps=10, guidance=guidance))
        return float((out[2:, wrist, 1] - out[2:, 0, 1]).mean())     # above the pelvis, metres

    raised = wrist_height("raise the left arm", 0.0)
    others = [wrist_height(i, 0.0) for i in INSTRUCTIONS if i != "raise the left arm"]
    assert raised > max(others) + 0.1
    assert wrist_height("raise the left arm", 2.0) > raised + 0.05


def test_eps_prediction_trains_too(data, tmp_path):
    cfg = tiny(max_steps=30, val_every=30, checkpoint_every=30)
    cfg["diffusion"]["prediction"] = "eps"
    cfg["coordinator"]["enabled"] = False
    before = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu")).validate()
    state = T.train(cfg, tmp_path, data=data, embed=synthetic_embed, log=quiet)
    assert state["history"][-1]["val_x0_mse"] < before["val_x0_mse"]
    assert "coord_loss" not in state["history"][-1]                # coordinator off: not trained


def test_resume_gives_the_uninterrupted_result(data, tmp_path):
    cfg = tiny(max_steps=7, checkpoint_every=3, val_every=5, log_every=1)
    full = T.train(cfg, tmp_path / "full", data=data, embed=synthetic_embed, log=quiet)
    part = T.train(cfg, tmp_path / "cut", data=data, embed=synthetic_embed, stop_after_steps=4, log=quiet)
    assert part["step"] == 4
    resumed = T.train(cfg, tmp_path / "cut", data=data, embed=synthetic_embed, resume=True, log=quiet)
    assert resumed["step"] == 7
    for key in ("denoiser", "denoiser_train", "coordinator"):
        for name, tensor in full[key].items():
            assert torch.equal(tensor, resumed[key][name]), (key, name)
    assert [h["loss"] for h in full["history"]] == [h["loss"] for h in resumed["history"]]
    other = tiny(max_steps=7)
    other["model"]["d_model"] = 16
    with pytest.raises(SystemExit, match="different model"):
        T.train(other, tmp_path / "cut", data=data, embed=synthetic_embed, resume=True, log=quiet)


def test_wall_clock_limit_stops_cleanly(data, tmp_path):
    cfg = tiny(max_steps=10_000, max_minutes=0.0001)
    messages = []
    state = T.train(cfg, tmp_path, data=data, embed=synthetic_embed, log=messages.append)
    assert 1 <= state["step"] < 10_000
    assert "wall-clock limit" in messages[-1]
    assert T.load_checkpoint(tmp_path / "last.pt")["step"] == state["step"]


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="unknown keys"):
        T.merge_config({"train": {"batchsize": 3}})
    with pytest.raises(ValueError, match="unknown config section"):
        T.merge_config({"optimiser": {}})
    with pytest.raises(ValueError, match="prediction"):
        T.merge_config({"diffusion": {"prediction": "v"}})
    shipped = T.load_config(REPO / "models" / "configs" / "shipped.json")
    assert shipped["train"]["max_minutes"] > 0


def test_instruction_embeddings_compute_each_text_once_and_persist(tmp_path):
    calls = []

    def embed(texts):
        calls.append(list(texts))
        return synthetic_embed(texts)

    store = tmp_path / "text" / "instructions.npz"
    cache = InstructionEmbeddings(embed, store)
    a = cache(["walk faster", "crouch while walking", "walk faster"])
    b = cache(["crouch while walking", "walk faster"])
    assert calls == [["crouch while walking", "walk faster"]]
    np.testing.assert_array_equal(a[0], b[1])
    assert a.shape == (3, 384) and a.dtype == np.float32
    cache.save()
    again = InstructionEmbeddings(embed, store)                  # a later run: nothing re-embedded
    np.testing.assert_array_equal(again(["walk faster", "crouch while walking"]), a[[0, 1]])
    assert len(calls) == 1 and len(again) == 2


def test_wall_clock_lr_schedule_decays_with_time(data):
    cfg = tiny(max_steps=1000, max_minutes=10.0, warmup_steps=0, lr_clock="wall")
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    assert trainer.lr_factor(0) == pytest.approx(1.0)
    trainer.minutes_before = 5.0                                 # half the time used: half-way down
    assert trainer.lr_factor(0) == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-3)
    trainer.minutes_before = 20.0
    assert trainer.lr_factor(0) == pytest.approx(0.1)


def test_ddp_two_gloo_ranks_stay_in_sync(tmp_path):
    cfg = json.loads(TINY.read_text())
    cfg["train"].update(max_steps=4, checkpoint_every=2, val_every=4)
    config = tmp_path / "ddp.json"
    config.write_text(json.dumps(cfg))
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(torchrun + ["-m", "tests.models.train_synthetic", "--config", str(config),
                                      "--out", str(tmp_path / "out")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "x 2 rank(s)" in proc.stdout
    digests = {(tmp_path / "out" / f"rank{r}.sha").read_text() for r in (0, 1)}
    assert len(digests) == 1                                   # both ranks hold the same weights
    assert T.load_checkpoint(tmp_path / "out" / "last.pt")["step"] == 4


def test_pelvis_loss_weight_reweights_only_the_pelvis_channels(data):
    """``train.pelvis_loss_weight`` scales the 3 pelvis channels of the MSE (mean weight kept at 1): weight 1
    is the plain MSE, and a batch whose only error is on the pelvis scores exactly w / mean(w) of it."""
    trainer = T.Trainer(tiny(), data, synthetic_embed, torch.device("cpu"))
    batch = trainer.denoiser_batch(np.random.default_rng(0), torch.Generator().manual_seed(0), 8, dropout=0.0)
    net = trainer.denoiser
    plain = float(trainer.denoiser_loss(net, batch))
    _, target, _, _ = trainer.denoiser_outputs(net, batch)
    assert plain == pytest.approx(float(torch.nn.functional.mse_loss(
        trainer.denoiser_outputs(net, batch)[0][:, 2:], target[:, 2:])), rel=1e-6)
    weighted = T.Trainer(tiny(pelvis_loss_weight=10.0), data, synthetic_embed, torch.device("cpu"))
    weighted.denoiser.load_state_dict(net.state_dict())
    pred, target, _, _ = weighted.denoiser_outputs(weighted.denoiser, batch)
    err = ((pred - target)[:, 2:] ** 2).mean(dim=(0, 1))
    mean_w = (10.0 * 3 + 81) / 84
    expect = float((10.0 * err[:3].sum() + err[3:].sum()) / 84 / mean_w)
    assert float(weighted.denoiser_loss(weighted.denoiser, batch)) == pytest.approx(expect, rel=1e-5)
    assert expect != pytest.approx(plain, rel=1e-3)


def test_kept_channel_weights_follow_the_parts_an_edit_kept_and_what_they_hang_from():
    """Kept parts get the weight on their keypoints' channels; a part below a changed one does not (its
    pelvis-relative positions move with it): a bent torso unweights the arms, a changed root everything."""
    from motionrefit_addon.core.skeleton import EDIT_PARTS
    names = list(EDIT_PARTS)

    def row(*changed):
        return [1.0 if n in changed else 0.0 for n in names]

    parts = torch.tensor([row("right_arm"), row("head_torso"), row("root"), row()])
    w = T.kept_channel_weights(parts, 3.0)
    assert w.shape == (4, 84)

    def part_w(i, name):
        values = w[i, [3 * j + a for j in EDIT_PARTS[name] for a in range(3)]]
        assert bool((values == values[0]).all())
        return float(values[0])

    assert [part_w(0, n) for n in names] == [3.0 if n != "right_arm" else 1.0 for n in names]
    assert {n: part_w(1, n) for n in names} == {"left_arm": 1.0, "right_arm": 1.0, "legs": 3.0,
                                                "head_torso": 1.0, "root": 3.0}
    assert all(part_w(2, n) == 1.0 for n in names)
    assert all(part_w(3, n) == 3.0 for n in names)
    covered = sorted(3 * j + a for n in names for j in EDIT_PARTS[n] for a in range(3))
    others = [c for c in range(84) if c not in covered]
    assert bool((w[:, others] == 1.0).all())                   # keypoints of no part keep weight 1


def test_kept_part_loss_weight_reweights_the_kept_channels(data):
    """``train.kept_part_loss_weight`` weighs each sample's kept-part channels (mean weight over the batch
    kept at 1): the loss equals the hand-computed weighted MSE, and weight 1 is the plain MSE."""
    trainer = T.Trainer(tiny(kept_part_loss_weight=4.0), data, synthetic_embed, torch.device("cpu"))
    batch = trainer.denoiser_batch(np.random.default_rng(0), torch.Generator().manual_seed(0), 8, dropout=0.0)
    assert 0 < float(batch["parts"].mean()) < 1
    pred, target, _, _ = trainer.denoiser_outputs(trainer.denoiser, batch)
    w = T.kept_channel_weights(batch["parts"], 4.0)[:, None, :]
    assert float(w.min()) == 1.0 and float(w.max()) == 4.0
    err = (pred - target)[:, 2:] ** 2
    expect = float((err * w).mean() / w.mean())
    assert float(trainer.denoiser_loss(trainer.denoiser, batch)) == pytest.approx(expect, rel=1e-5)
    assert expect != pytest.approx(float(err.mean()), rel=1e-3)
    plain = T.Trainer(tiny(kept_part_loss_weight=1.0), data, synthetic_embed, torch.device("cpu"))
    plain.denoiser.load_state_dict(trainer.denoiser.state_dict())
    assert float(plain.denoiser_loss(plain.denoiser, batch)) == pytest.approx(float(err.mean()), rel=1e-5)


def test_velocity_loss_adds_the_frame_difference_error_from_the_last_context_frame(data):
    """``train.velocity_loss_weight`` adds the MSE of the x0 estimate's frame-to-frame differences; the first
    difference starts at the clean context, and a prediction equal to the target scores 0 on both terms."""
    trainer = T.Trainer(tiny(velocity_loss_weight=2.0), data, synthetic_embed, torch.device("cpu"))
    batch = trainer.denoiser_batch(np.random.default_rng(0), torch.Generator().manual_seed(0), 8, dropout=0.0)
    pred, target, x0_hat, x0 = trainer.denoiser_outputs(trainer.denoiser, batch)
    plain = float(((pred[:, 2:] - target[:, 2:]) ** 2).mean())
    full = torch.cat([x0[:, :2], x0_hat[:, 2:]], dim=1)
    vel = float((((full[:, 2:] - full[:, 1:-1]) - (x0[:, 2:] - x0[:, 1:-1])) ** 2).mean())
    assert vel > 0
    assert float(trainer.denoiser_loss(trainer.denoiser, batch)) == pytest.approx(plain + 2.0 * vel, rel=1e-5)
    # a constant offset on the generated frames costs in the MSE and, through the join to the context, in
    # the first difference only
    trainer.denoiser_outputs = lambda net, b: (x0 + 0.1, x0, x0 + 0.1, x0)
    expect = 0.01 + 2.0 * 0.01 / (x0.shape[1] - 2)
    assert float(trainer.denoiser_loss(trainer.denoiser, batch)) == pytest.approx(expect, rel=1e-5)


def test_part_head_learns_which_parts_an_instruction_edits(data, tmp_path):
    cfg = tiny(max_steps=150, val_every=150, checkpoint_every=150, part_loss_weight=1.0)
    cfg["model"]["part_head"] = True
    before = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu")).validate()
    state = T.train(cfg, tmp_path, data=data, embed=synthetic_embed, log=quiet)
    after = state["history"][-1]
    assert after["val_part_acc"] >= 0.9 > before["val_part_acc"]
    den = T.load_trained(tmp_path / "last.pt").denoiser
    from tests.models.synthetic import PARTS
    probs = torch.sigmoid(den.part_logits(torch.from_numpy(synthetic_embed(list(PARTS))))).detach().numpy()
    np.testing.assert_array_equal(probs > 0.5, np.array(list(PARTS.values())) > 0)


def test_compact_state_carries_training_to_another_machine(data, tmp_path):
    """A run writes the small state file at each checkpoint; a run on a fresh output folder (another
    machine, a later session) continues from it: same step, weights, history, and it keeps rewriting it."""
    cfg = tiny(max_steps=6, checkpoint_every=3, val_every=3, log_every=1)
    state_file = tmp_path / "state" / "v.pt"
    first = T.train(cfg, tmp_path / "a", data=data, embed=synthetic_embed, state_file=state_file, log=quiet)
    compact = T.load_checkpoint(state_file)
    assert compact["format"] == T.COMPACT_FORMAT and compact["step"] == 6
    assert all(v.dtype == torch.float16 for v in compact["denoiser"].values())
    assert state_file.stat().st_size < 0.6 * (tmp_path / "a" / "last.pt").stat().st_size
    messages = []
    more = tiny(max_steps=9, checkpoint_every=3, val_every=3, log_every=1)
    trainer = T.Trainer(more, data, synthetic_embed, torch.device("cpu"))
    trainer.load_compact(compact)
    for name, tensor in first["denoiser"].items():        # the EMA weights, to float16 precision
        torch.testing.assert_close(trainer.denoiser.state_dict()[name], tensor.half().float())
    restarted = trainer.lr_factor(6)
    trainer.warm_restart_at = None
    assert restarted == pytest.approx(trainer.lr_factor(6) / more["train"]["warmup_steps"])   # warm-up repeated
    second = T.train(more, tmp_path / "b", data=data, embed=synthetic_embed, state_file=state_file,
                     log=messages.append)
    assert any("compact state" in m and "step 6" in m for m in messages)
    assert second["step"] == 9 and T.load_checkpoint(state_file)["step"] == 9
    assert [h["step"] for h in second["history"]][:len(first["history"])] == [h["step"] for h in first["history"]]
    other = tiny(max_steps=12)
    other["model"]["d_model"] = 16
    with pytest.raises(SystemExit, match="different model"):
        T.train(other, tmp_path / "c", data=data, embed=synthetic_embed, state_file=state_file, log=quiet)


def test_training_starts_from_exported_weights(data, tmp_path):
    """--init-weights: the denoiser starts as the exported ONNX graph computes (parity-checked import)."""
    cfg = tiny(max_steps=3, checkpoint_every=3, val_every=3)
    trained = T.train(cfg, tmp_path / "run", data=data, embed=synthetic_embed, log=quiet)
    from exporter.__main__ import main as export_main
    export_main(["denoiser", "--checkpoints", str(tmp_path / "run"), "--out", str(tmp_path / "w")])
    cfg2 = tiny(max_steps=3)
    cfg2["model"]["part_head"] = True          # a new head may be added on top of the exported network
    trainer = T.Trainer(cfg2, data, synthetic_embed, torch.device("cpu"))
    trainer.load_exported(tmp_path / "w")
    for name, tensor in trained["denoiser"].items():
        torch.testing.assert_close(trainer.denoiser.state_dict()[name], tensor, atol=1e-6, rtol=1e-6)
    assert trainer.init_from["model_version"] == "step-3"


def test_cooldown_branch_decays_to_zero_and_ends_on_time(data, tmp_path):
    """``train.cooldown_start/steps``: the cosine holds its value at the start, the rate then falls linearly
    (1 - k/n at the cooldown's k-th step) and the run ends at start + n, before ``max_steps``."""
    cfg = tiny(max_steps=1000, warmup_steps=0, cooldown_start=4, cooldown_steps=4, val_every=100, log_every=1,
               checkpoint_every=100)
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    plain = T.Trainer(tiny(max_steps=1000, warmup_steps=0), data, synthetic_embed, torch.device("cpu"))
    assert [trainer.lr_factor(s) for s in range(4)] == [plain.lr_factor(s) for s in range(4)]
    at_start = plain.lr_factor(4)
    assert [trainer.lr_factor(s) for s in range(4, 9)] == pytest.approx(
        [at_start, 0.75 * at_start, 0.5 * at_start, 0.25 * at_start, 0.0])
    assert trainer.last_step == 8 and plain.last_step == 1000
    messages = []
    state = T.train(cfg, tmp_path, data=data, embed=synthetic_embed, log=messages.append)
    assert state["step"] == 8
    assert any("end of the cooldown" in m for m in messages)
    lrs = [h["lr"] for h in state["history"] if "lr" in h]
    assert lrs[-1] == pytest.approx(cfg["train"]["lr"] * 0.25 * at_start)
    assert "val_x0_mse" in state["history"][-1]              # validated at the last step


def test_architecture_lets_the_triplet_augmentations_change_on_resume():
    """A run may resume with other triplet settings (what is sampled), not with another normaliser or model."""
    base = tiny()
    other = tiny()
    other["data"]["triplets"] = {"donor_style_match_prob": 0.5, "mirror_prob": 0.5}
    assert T.architecture(other) == T.architecture(base)
    other["data"]["normalizer"] = "models/data/another_normalizer.json"
    assert T.architecture(other) != T.architecture(base)
    wider = tiny()
    wider["model"]["d_model"] = 2 * base["model"]["d_model"]
    assert T.architecture(wider) != T.architecture(base)


def test_run_steps_ends_a_run_after_that_many_steps(data, tmp_path, capsys):
    """``--run-steps N``: this run stops after N steps with its checkpoint saved; ``--resume`` goes on from there."""
    args = ["--config", str(TINY), "--out", str(tmp_path), "--resume", "--run-steps", "3", "--set", "train.log_every=1"]
    assert T.main(args, data=data, embed=synthetic_embed)["step"] == 3
    assert T.main(args, data=data, embed=synthetic_embed)["step"] == 6
    assert T.load_checkpoint(tmp_path / "last.pt")["step"] == 6
    assert "stop_after_steps" in capsys.readouterr().out
