"""Growing a trained network (``--init-from`` a checkpoint or compact state of a smaller one): adaptive norm
(``model.adaptive_norm``, adaLN: the condition modulates every block, the modulation starting at zero) and more
blocks (``model.n_layers``, appended with their residual outputs at zero). Either way the grown network computes
what the old one did; it trains, exports with parity and reads back from its ONNX graph."""
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models import train as T  # noqa: E402
from models.networks import Denoiser, DenoiserConfig  # noqa: E402
from tests.models.synthetic import TINY_CONFIG as TINY, quiet, synthetic_embed  # noqa: E402


def tiny(**train):
    cfg = T.load_config(TINY)
    cfg["train"].update(train)
    return cfg


def _inputs(seed=0, b=3):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, 16, 84, generator=g), torch.rand(b, 16, 84, generator=g) * 2 - 1,
            torch.tensor([0.0, 40.0, 99.0])[:b], torch.randn(b, 384, generator=g) * 0.05,
            torch.tensor([0.0, 0.5, 0.9])[:b])


def test_zero_modulation_is_the_plain_network_and_trained_modulation_is_not():
    plain = Denoiser(DenoiserConfig(d_model=32, n_layers=2, n_heads=2, part_head=True)).eval()
    grown = Denoiser(DenoiserConfig(d_model=32, n_layers=2, n_heads=2, part_head=True, adaptive_norm=True)).eval()
    missing, unexpected = grown.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == [f"blocks.{i}.mod.1.{p}" for i in (0, 1) for p in ("bias", "weight")]
    x = _inputs()
    with torch.no_grad():
        assert torch.equal(grown(*x), plain(*x))
        grown.blocks[1].mod[1].weight.normal_(std=0.1)
        moved = grown(*x)
        assert not torch.allclose(moved, plain(*x), atol=1e-4)
        # the modulation reads the condition: another instruction changes its effect
        other = list(x)
        other[3] = torch.randn(3, 384) * 0.05
        delta = (moved - plain(*x)) - (grown(*other) - plain(*other))
        assert delta.abs().max() > 1e-5
    assert DenoiserConfig().adaptive_norm is False
    assert not any(".mod." in k for k in plain.state_dict())          # the v2 layout is unchanged


def test_grows_only_by_switching_a_growth_option_on():
    base = T.architecture(tiny())
    on = tiny()
    on["model"]["adaptive_norm"] = True
    assert T.grows(base, T.architecture(on))
    assert not T.grows(T.architecture(on), base)                      # never drops trained modules
    assert not T.grows(base, base)
    wider = tiny()
    wider["model"].update(adaptive_norm=True, d_model=16)
    assert not T.grows(base, T.architecture(wider))
    deeper = tiny()
    deeper["model"]["n_layers"] += 2
    assert T.grows(base, T.architecture(deeper)) and not T.grows(T.architecture(deeper), base)
    deeper["model"]["adaptive_norm"] = True
    assert T.grows(base, T.architecture(deeper)) and T.grows(T.architecture(on), T.architecture(deeper))


@pytest.fixture(scope="module")
def v2_run(data, tmp_path_factory):
    """A few steps of the tiny config without adaptive norm: checkpoint and compact state to grow from."""
    out = tmp_path_factory.mktemp("v2")
    cfg = tiny(max_steps=6, val_every=6, checkpoint_every=6)
    T.train(cfg, out, data=data, embed=synthetic_embed, state_file=out / "state.pt", log=quiet)
    return out


@pytest.mark.parametrize("source", ["last.pt", "state.pt"])
def test_a_run_grows_from_a_checkpoint_or_compact_state_and_starts_where_it_was(data, v2_run, tmp_path, source):
    src = T.load_checkpoint(v2_run / source)
    cfg = tiny(max_steps=4, val_every=4, checkpoint_every=4)
    cfg["model"]["adaptive_norm"] = True
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    trainer.load_init(src, v2_run / source)
    plain = Denoiser(DenoiserConfig.from_dict(src["config"]["model"])).eval()
    plain.load_state_dict({k: v.float() for k, v in src["denoiser"].items()})
    x = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(trainer.ema.eval()(*x), plain(*x), atol=2e-6, rtol=0)
    assert trainer.step_count == 0 and trainer.init_from["grown_from"]["adaptive_norm"] is False

    state = T.train(cfg, tmp_path / "grown", data=data, embed=synthetic_embed, init_from=v2_run / source, log=quiet)
    assert state["step"] == 4 and state["init_from"]["step"] == 6
    mod = [v for k, v in state["denoiser_train"].items() if ".mod." in k and k.endswith("weight")]
    assert mod and all(v.abs().max() > 0 for v in mod)                  # the new modulation trains
    wider = tiny(max_steps=2)
    wider["model"].update(adaptive_norm=True, d_model=48)
    with pytest.raises(SystemExit, match="adaptive_norm"):
        T.train(wider, tmp_path / "wider", data=data, embed=synthetic_embed, init_from=v2_run / source, log=quiet)


def test_an_adaptive_norm_denoiser_exports_with_parity_and_reads_back(data, v2_run, tmp_path):
    from exporter.__main__ import main as export_main
    from exporter.onnx_import import denoiser_state_from_onnx, infer_config

    cfg = tiny(max_steps=3, val_every=3, checkpoint_every=3)
    cfg["model"]["adaptive_norm"] = True
    state = T.train(cfg, tmp_path / "run", data=data, embed=synthetic_embed, init_from=v2_run / "last.pt", log=quiet)
    assert export_main(["denoiser", "--checkpoints", str(tmp_path / "run"), "--out", str(tmp_path / "w")]) == 0
    from motionrefit_addon.core.weights import load_manifest
    assert load_manifest(tmp_path / "w", required=("denoiser",)).model_version == "step-6+3"   # grown at 6, 3 since
    assert all(c.adaptive_norm for c in infer_config(tmp_path / "w" / "denoiser.onnx"))
    read = denoiser_state_from_onnx(tmp_path / "w" / "denoiser.onnx")
    for name, tensor in state["denoiser"].items():
        torch.testing.assert_close(read[name], tensor, atol=1e-6, rtol=1e-6)


def test_compact_writes_a_checkpoints_compact_state_that_a_run_continues_from(data, v2_run, tmp_path):
    """``--compact CHECKPOINT --state FILE``: the state a run given ``--state`` would have written there."""
    state_file = tmp_path / "state.pt"
    compact = T.main(["--compact", str(v2_run / "last.pt"), "--state", str(state_file)])
    written, by_the_run = T.load_checkpoint(state_file), T.load_checkpoint(v2_run / "state.pt")
    assert compact["step"] == written["step"] == by_the_run["step"] == 6
    for part in ("denoiser", "coordinator"):
        assert set(written[part]) == set(by_the_run[part])
        for name, tensor in by_the_run[part].items():
            assert written[part][name].dtype == torch.float16 and torch.equal(written[part][name], tensor)
    assert written["history"] == by_the_run["history"] and written["format"] == T.COMPACT_FORMAT
    with pytest.raises(SystemExit):
        T.main(["--compact", str(v2_run / "last.pt")])                   # where to? --state is required


@pytest.mark.parametrize("adaptive", [False, True])
def test_an_appended_zero_residual_block_is_the_identity(adaptive):
    small = Denoiser(DenoiserConfig(d_model=32, n_layers=2, n_heads=2, adaptive_norm=adaptive)).eval()
    deep = Denoiser(DenoiserConfig(d_model=32, n_layers=3, n_heads=2, adaptive_norm=adaptive)).eval()
    with torch.no_grad():                               # a trained-looking network: modulation off zero
        for p in small.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    missing, unexpected = deep.load_state_dict(small.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("blocks.2.") for k in missing)
    x = _inputs()
    with torch.no_grad():
        assert not torch.allclose(deep(*x), small(*x), atol=1e-4)   # a fresh block changes the output
        deep.blocks[2].zero_residual()
        assert torch.equal(deep(*x), small(*x))


def test_a_run_grows_deeper_from_a_grown_state_and_keeps_the_steps_in_its_name(data, v2_run, tmp_path):
    """Adaptive norm first (6 steps, then 3), then one more block (2 steps): the deeper run starts as the
    same function, its new block trains, and the exported weights are named step-6+3+2."""
    from exporter.__main__ import main as export_main
    from motionrefit_addon.core.weights import load_manifest

    cfg = tiny(max_steps=3, val_every=3, checkpoint_every=3)
    cfg["model"]["adaptive_norm"] = True
    T.train(cfg, tmp_path / "ada", data=data, embed=synthetic_embed, init_from=v2_run / "last.pt",
            state_file=tmp_path / "ada.pt", log=quiet)
    src = T.load_checkpoint(tmp_path / "ada.pt")
    assert T.model_version_of(src) == "step-6+3"
    deep = tiny(max_steps=2, val_every=2, checkpoint_every=2)
    deep["model"].update(adaptive_norm=True, n_layers=2)
    trainer = T.Trainer(deep, data, synthetic_embed, torch.device("cpu"))
    trainer.load_init(src, tmp_path / "ada.pt")
    before = Denoiser(DenoiserConfig.from_dict(src["config"]["model"])).eval()
    before.load_state_dict({k: v.float() for k, v in src["denoiser"].items()})
    x = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(trainer.ema.eval()(*x), before(*x), atol=2e-6, rtol=0)
    assert trainer.init_from["grown_from"]["n_layers"] == 1 and trainer.init_from["version"] == "step-6+3"

    state = T.train(deep, tmp_path / "deep", data=data, embed=synthetic_embed, init_from=tmp_path / "ada.pt", log=quiet)
    out = [v for k, v in state["denoiser_train"].items() if k.startswith("blocks.1.") and "proj" in k]
    assert out and all(v.abs().max() > 0 for v in out)                  # the new block's outputs train
    assert export_main(["denoiser", "--checkpoints", str(tmp_path / "deep"), "--out", str(tmp_path / "w")]) == 0
    assert load_manifest(tmp_path / "w", required=("denoiser",)).model_version == "step-6+3+2"
    shallower = tiny(max_steps=2)
    shallower["model"].update(adaptive_norm=True, n_layers=1)
    with pytest.raises(SystemExit, match="adding blocks"):
        T.train(shallower, tmp_path / "shallow", data=data, embed=synthetic_embed,
                init_from=tmp_path / "deep" / "last.pt", log=quiet)


def test_dropout_is_a_training_setting_a_run_may_change_on_resume(data, v2_run, tmp_path):
    """No parameter depends on the dropout rate: a run continues from a state trained without dropout with
    ``model.dropout`` set (and its network really drops), while a changed width is still refused."""
    assert T.architecture(tiny()) == T.architecture({**tiny(), "model": {**tiny()["model"], "dropout": 0.1}})
    cfg = tiny(max_steps=8, val_every=8, checkpoint_every=8)
    cfg["model"]["dropout"] = 0.1
    state_file = tmp_path / "state.pt"
    state_file.write_bytes((v2_run / "state.pt").read_bytes())
    state = T.train(cfg, tmp_path / "dropout", data=data, embed=synthetic_embed, state_file=state_file, log=quiet)
    assert state["step"] == 8 and state["config"]["model"]["dropout"] == 0.1
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    assert {m.p for m in trainer.denoiser.modules() if isinstance(m, torch.nn.Dropout)} == {0.1}
    wider = tiny(max_steps=9)
    wider["model"]["d_model"] = 48
    with pytest.raises(SystemExit, match="different model"):
        T.train(wider, tmp_path / "wider", data=data, embed=synthetic_embed, state_file=state_file, log=quiet)
