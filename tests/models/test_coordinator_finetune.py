"""Coordinator at low noise: ``coordinator.t_max`` (training noise levels and the sampler's guidance gate),
coordinator-only fine-tuning from a checkpoint (``--init-from`` + ``train.only=coordinator``) and the
optional velocity input features."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models import train as T  # noqa: E402
from models.networks import Coordinator, CoordinatorConfig, numpy_coordinator_grad_fn  # noqa: E402
from tests.models.synthetic import TINY_CONFIG as TINY, quiet, synthetic_embed  # noqa: E402


@pytest.fixture(scope="module")
def base_checkpoint(data, tmp_path_factory):
    """20 steps of the tiny config (both networks): the run to fine-tune."""
    out = tmp_path_factory.mktemp("base")
    cfg = T.load_config(TINY)
    cfg["train"].update(max_steps=20, val_every=20, checkpoint_every=20)
    T.train(cfg, out, data=data, embed=synthetic_embed, log=quiet)
    return out / "last.pt"


def test_coordinator_noise_levels_respect_t_max(data):
    cfg = T.load_config(TINY)
    assert cfg["coordinator"]["t_max"] is None                      # default: every step, as before
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    ts = torch.cat([trainer.coordinator_batch(np.random.default_rng(i), torch.Generator().manual_seed(i), 64)["t"]
                    for i in range(20)])
    assert ts.max() > 50
    cfg["coordinator"]["t_max"] = 7
    trainer = T.Trainer(cfg, data, synthetic_embed, torch.device("cpu"))
    ts = torch.cat([trainer.coordinator_batch(np.random.default_rng(i), torch.Generator().manual_seed(i), 64)["t"]
                    for i in range(20)])
    assert ts.min() == 0 and ts.max() == 7                          # [0, t_max], both ends reached
    assert 0.45 < (ts == 0).float().mean() < 0.65                   # half clean + 1/8 of the rest
    with pytest.raises(ValueError, match="t_max"):
        T.merge_config({"coordinator": {"t_max": 100}})
    with pytest.raises(ValueError, match="train.only"):
        T.merge_config({"train": {"only": "denoiser"}})


def test_coordinator_only_finetune_keeps_the_denoiser_bit_identical(data, base_checkpoint, tmp_path):
    base = T.load_checkpoint(base_checkpoint)
    out = tmp_path / "ft"
    state = T.main(["--init-from", str(base_checkpoint), "--out", str(out), "--set", "train.only=coordinator",
                    "--set", "coordinator.t_max=5", "--set", "train.max_steps=15", "--set", "train.val_every=15"],
                   data=data, embed=synthetic_embed)
    ck = T.load_checkpoint(out / "last.pt")
    assert ck["step"] == 15 and ck["init_from"]["step"] == 20
    assert ck["config"]["coordinator"]["t_max"] == 5 and ck["config"]["train"]["only"] == "coordinator"
    for key in ("denoiser", "denoiser_train"):
        assert set(ck[key]) == set(base[key])
        for name, tensor in base[key].items():
            assert torch.equal(ck[key][name], tensor), (key, name)
    assert ck["optimizer"]["state"].keys() == base["optimizer"]["state"].keys()
    changed = [n for n, v in base["coordinator"].items() if not torch.equal(ck["coordinator"][n], v)]
    assert changed                                                   # the coordinator did train
    assert ck["normalizer"] == base["normalizer"]
    val = [h for h in state["history"] if "val_coord_acc" in h]
    assert val and "val_x0_mse" not in val[-1]                       # held-out accuracy is logged
    model = T.load_trained(out / "last.pt")                          # same format: loads for export
    assert model.coordinator is not None
    with pytest.raises(SystemExit):                                  # never overwrite the source run
        T.main(["--init-from", str(base_checkpoint), "--out", str(base_checkpoint.parent),
                "--set", "train.only=coordinator"], data=data, embed=synthetic_embed)


def test_velocity_features_flag_defaults_to_the_old_network():
    old = Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2))
    assert CoordinatorConfig.from_dict({"d_model": 16, "n_layers": 1, "n_heads": 2}).velocity_features is False
    Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2)).load_state_dict(old.state_dict())
    torch.manual_seed(0)
    vel = Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2, velocity_features=True)).eval()
    x = torch.rand(3, 16, 84) * 2 - 1
    t = torch.zeros(3)
    assert vel(x, t).shape == (3,)
    assert not torch.allclose(vel(x, t), vel(x + torch.linspace(0, 0.5, 16)[None, :, None], t))


def test_sampler_guides_only_at_steps_up_to_t_max():
    from motionrefit_addon.core.schedulers import DDIMScheduler
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.sampler import edit_keypoints
    from motionrefit_addon.core.settings import EditSettings
    from tests.models.synthetic import synthetic_sequence

    from models.networks import Denoiser, DenoiserConfig, numpy_denoise_fn

    torch.manual_seed(0)
    den = numpy_denoise_fn(Denoiser(DenoiserConfig(d_model=16, n_layers=1, n_heads=2)))
    coord_fn = numpy_coordinator_grad_fn(Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2)))
    calls = []

    def counting(x, t):
        calls.append(1)
        return coord_fn(x, t)

    norm = Normalizer(np.array([-1.0, -0.1, -1.0]), np.array([1.0, 1.9, 1.0]))
    seq = synthetic_sequence(16, seed=3)
    timesteps = DDIMScheduler().set_timesteps(10)                   # ... 44 33 22 11 0
    kw = dict(steps=10, coordinator_strength=0.5, coordinator_steps=5)
    edit_keypoints(seq, np.zeros(384, np.float32), den, counting, norm, EditSettings(**kw))
    assert len(calls) == 5
    calls.clear()
    gated = edit_keypoints(seq, np.zeros(384, np.float32), den, counting, norm, EditSettings(coordinator_t_max=20, **kw))
    assert len(calls) == int((timesteps[-5:] <= 20).sum()) == 2
    calls.clear()
    plain = edit_keypoints(seq, np.zeros(384, np.float32), den, counting, norm, EditSettings(coordinator_t_max=-1, **kw))
    assert not calls and not np.allclose(gated, plain)


def test_exporter_carries_t_max_to_the_manifest_and_builds_velocity_coordinators(base_checkpoint, tmp_path):
    from exporter.networks import build_networks, manifest_fields

    ck = T.load_checkpoint(base_checkpoint)
    assert "coordinator_t_max" not in manifest_fields(ck, base_checkpoint)["sampler_defaults"]
    ck["config"]["coordinator"].update(t_max=12, velocity_features=True)
    ck["coordinator"] = Coordinator(T.coordinator_config(ck["config"])).state_dict()
    path = tmp_path / "last.pt"
    T.save_checkpoint(ck, tmp_path)
    assert manifest_fields(ck, path)["sampler_defaults"]["coordinator_t_max"] == 12
    _, coord = build_networks(ck)
    assert coord.cfg.velocity_features and coord.in_motion.in_features == 168
