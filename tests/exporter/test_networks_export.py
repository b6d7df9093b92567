"""Denoiser / coordinator export from a (tiny, random) models.train checkpoint through the CLI:
parity with torch, the coordinator's gradient against autograd, byte-identical re-export, the
manifest fields, the parity gate (a wrong graph never replaces shipped files) and ``check``."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from exporter import networks  # noqa: E402
from exporter.__main__ import main  # noqa: E402
from motionrefit_addon.core.diffusion import NoiseSchedule  # noqa: E402
from motionrefit_addon.core.weights import load_manifest, open_session  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_checkpoint):
    from tests.exporter.conftest import SHIPPED

    folder = tmp_path_factory.mktemp("export") / "weights"
    shutil.copytree(SHIPPED, folder)
    assert main(["denoiser", "--checkpoints", str(tiny_checkpoint), "--out", str(folder)]) == 0
    assert main(["coordinator", "--checkpoints", str(tiny_checkpoint), "--out", str(folder)]) == 0
    ck, _ = networks.load_checkpoint(tiny_checkpoint)
    return folder, ck


def test_manifest_after_network_export(exported):
    folder, ck = exported
    m = load_manifest(folder)
    assert set(m.files) == {"text_encoder", "tokenizer", "denoiser", "coordinator"}
    assert m.model_version == "step-7"
    # the normaliser travels whole, its layout (kind) included: dropping the kind decodes wrongly
    from tests.exporter.conftest import TINY_NORMALIZER
    assert m.constants["normalizer"] == TINY_NORMALIZER
    assert m.export["checkpoint"]["fixed_pairs_only"] is False
    assert m.constants["diffusion"] == ck["config"]["diffusion"]
    # the sampler section, plus the noise limit the coordinator was trained at (coordinator.t_max)
    defaults = dict(m.sampler_defaults)
    t_max = defaults.pop("coordinator_t_max", None)
    assert defaults.pop("sampler") == "ddim"             # the manifest names the sampler kind
    assert defaults == ck["config"]["sampler"]
    assert t_max is None or 0 <= t_max < ck["config"]["diffusion"]["num_steps"]
    assert m.export["text_encoder"]["variant"]          # the text export info survived the merge
    assert not list(folder.glob("*.new"))


def test_denoiser_graph_matches_torch_for_several_batches(exported):
    folder, ck = exported
    den, _ = networks.build_networks(ck)
    sess = open_session(folder / networks.DENOISER_FILE)
    assert [i.name for i in sess.get_inputs()] == list(networks.DENOISER_INPUTS)
    assert [o.name for o in sess.get_outputs()] == ["prediction"]
    for batch in (1, 3, 7):
        arrays = networks.real_like_denoiser_inputs(batch, batch, NoiseSchedule())
        with torch.no_grad():
            ref = den(*[torch.from_numpy(a) for a in arrays]).numpy()
        got = sess.run(None, dict(zip(networks.DENOISER_INPUTS, arrays)))[0]
        assert got.shape == (batch, 16, 84)
        assert np.abs(got - ref).max() <= 1e-4
        assert np.abs(ref).max() > 0.1                  # not a trivially small output


def _autograd(coord, x, t, of):
    xt = torch.from_numpy(x).requires_grad_(True)
    logit = coord(xt, torch.from_numpy(t))
    (grad,) = torch.autograd.grad((logit if of == "logit" else torch.sigmoid(logit)).sum(), xt)
    return float(torch.sigmoid(logit).detach()[0]), grad.numpy()


def _assert_graph_matches_autograd(path, coord, of):
    sess = open_session(path)
    rng = np.random.default_rng(3)
    for t_value in (0.0, 4.0, 12.0, 42.0, 99.0):         # across the range and at the guided steps (t <= 20)
        x = rng.standard_normal((1, 16, 84)).astype(np.float32)
        t = np.array([t_value], np.float32)
        score, grad = _autograd(coord, x, t, of)
        s, g = sess.run(["score", "grad"], {"x": x, "t": t})
        assert s.shape == (1,) and g.shape == (1, 16, 84)
        assert abs(float(s[0]) - score) <= 1e-5
        assert np.abs(g - grad).max() <= 1e-4 * np.abs(grad).max()
        assert np.abs(grad).max() > 1e-6


def test_coordinator_gradient_matches_autograd(exported):
    """The default export is model v2's convention: the gradient of the logit, marked in the manifest."""
    folder, ck = exported
    _, coord = networks.build_networks(ck)
    _assert_graph_matches_autograd(folder / networks.COORDINATOR_FILE, coord, "logit")
    m = load_manifest(folder)
    assert m.coordinator_gradient == "logit" == m.constants["coordinator_gradient"]
    assert m.export["coordinator"]["gradient"] == "logit"


def test_probability_convention_export_and_the_shipped_weights_keep_theirs(tiny_checkpoint, weights_copy):
    """``--gradient probability`` exports the first rule's graph; a manifest without the key (every export
    before it: step-7868 and step-10026 among them) reads as that convention, and the key survives other
    exports. The shipped weights (step-23973 on) say ``logit``."""
    from tests.exporter.conftest import SHIPPED

    assert load_manifest(SHIPPED).coordinator_gradient == "logit"
    manifest = json.loads((weights_copy / "manifest.json").read_text())
    del manifest["constants"]["coordinator_gradient"]                    # as every export before the key
    (weights_copy / "manifest.json").write_text(json.dumps(manifest))
    assert load_manifest(weights_copy).coordinator_gradient == "probability"
    assert main(["coordinator", "--checkpoints", str(tiny_checkpoint), "--out", str(weights_copy),
                 "--gradient", "probability"]) == 0
    ck, _ = networks.load_checkpoint(tiny_checkpoint)
    _, coord = networks.build_networks(ck)
    _assert_graph_matches_autograd(weights_copy / networks.COORDINATOR_FILE, coord, "probability")
    assert load_manifest(weights_copy).coordinator_gradient == "probability"
    assert main(["coordinator", "--checkpoints", str(tiny_checkpoint), "--out", str(weights_copy)]) == 0
    assert main(["denoiser", "--checkpoints", str(tiny_checkpoint), "--out", str(weights_copy)]) == 0
    assert load_manifest(weights_copy).coordinator_gradient == "logit"      # kept through a denoiser export


def test_bad_gradient_convention_in_a_manifest_is_refused(weights_copy):
    from motionrefit_addon.core.weights import WeightsError

    manifest = json.loads((weights_copy / "manifest.json").read_text())
    manifest["constants"]["coordinator_gradient"] = "sigmoid"
    (weights_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(WeightsError, match="coordinator_gradient must be one of 'probability', 'logit'"):
        load_manifest(weights_copy)


def test_reexport_of_a_coordinator_read_back_from_its_graph(tiny_checkpoint, tmp_path):
    """``--values-from``: the coordinator of an exported folder (old convention) re-exported in the logit
    convention with its exact float32 weights, named by a float16 copy of the checkpoint (the compact
    training state's precision); the score is unchanged and the gradient is the old one over p (1 - p)."""
    from exporter.onnx_import import coordinator_state_from_onnx
    from models.networks import Coordinator

    old = tmp_path / "old"
    assert main(["coordinator", "--checkpoints", str(tiny_checkpoint), "--out", str(old), "--gradient", "probability"]) == 0
    ck, _ = networks.load_checkpoint(tiny_checkpoint)
    half = dict(ck, coordinator={k: v.to(torch.float16) for k, v in ck["coordinator"].items()})
    torch.save(half, tmp_path / "half.pt")
    new = tmp_path / "new"
    shutil.copytree(old, new)
    assert main(["coordinator", "--checkpoints", str(tmp_path / "half.pt"), "--values-from", str(old),
                 "--out", str(new)]) == 0
    _, coord = networks.build_networks(ck)                                  # the float32 original
    _assert_graph_matches_autograd(new / networks.COORDINATOR_FILE, coord, "logit")
    m = load_manifest(new, required=("coordinator",))
    assert m.coordinator_gradient == "logit"
    src = m.export["coordinator"]["values_from"]
    assert src["gradient"] == "probability" and src["sha256"] == load_manifest(old, required=()).files["coordinator"].sha256
    a, b = open_session(old / networks.COORDINATOR_FILE), open_session(new / networks.COORDINATOR_FILE)
    x, t = np.random.default_rng(9).uniform(-1, 1, (1, 16, 84)).astype(np.float32), np.array([8.0], np.float32)
    (s_old, g_old), (s_new, g_new) = a.run(None, {"x": x, "t": t}), b.run(None, {"x": x, "t": t})
    assert s_old == pytest.approx(s_new, abs=1e-7)
    p = float(s_old[0])
    np.testing.assert_allclose(g_old / (p * (1 - p)), g_new, atol=1e-5 * np.abs(g_new).max())
    # a template that is not the graph's coordinator is refused, naming the parameter
    torch.manual_seed(5)
    other = Coordinator(coord.cfg)
    with pytest.raises(ValueError, match="initializers match the template"):
        coordinator_state_from_onnx(old / networks.COORDINATOR_FILE, other)


def test_network_export_is_byte_identical(exported, tmp_path):
    folder, ck = exported
    den, coord = networks.build_networks(ck)
    assert networks.export_denoiser(den, tmp_path / "d.onnx").read_bytes() == (folder / "denoiser.onnx").read_bytes()
    assert networks.export_coordinator(coord, tmp_path / "c.onnx").read_bytes() == (folder / "coordinator.onnx").read_bytes()


def test_failed_parity_leaves_the_shipped_files_alone(exported, tiny_checkpoint, tmp_path, monkeypatch):
    """A wrong graph (the real exporter run on different weights) must be refused by the parity gate."""
    from models.networks import Denoiser

    folder, ck = exported
    work = tmp_path / "w"
    shutil.copytree(folder, work)
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    real_export = networks.export_denoiser

    def export_other_weights(denoiser, path):
        torch.manual_seed(123)
        return real_export(Denoiser(denoiser.cfg).eval(), path)

    monkeypatch.setattr(networks, "export_denoiser", export_other_weights)
    assert main(["denoiser", "--checkpoints", str(tiny_checkpoint), "--out", str(work)]) == 1
    assert {p.name: p.read_bytes() for p in work.iterdir()} == before


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(networks.CheckpointError, match="python -m models.train"):
        networks.load_checkpoint(tmp_path)


def test_check_command(exported, tiny_checkpoint, tmp_path, capsys):
    from exporter.check import run_checks

    folder, _ = exported
    assert main(["check", "--weights", str(folder), "--checkpoints", str(tiny_checkpoint)]) == 0
    out = capsys.readouterr().out
    for role in ("manifest", "text_encoder", "constants", "denoiser", "coordinator"):
        assert any(line.startswith(role) and " PASS " in line for line in out.splitlines()), out
    # A manifest whose normaliser lost its layout (kind) fails the constants row.
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["constants"]["normalizer"]["kind"]
    shutil.copytree(folder, tmp_path / "w0")
    (tmp_path / "w0" / "manifest.json").write_text(json.dumps(manifest))
    assert not run_checks(tmp_path / "w0", tiny_checkpoint, latency=False)
    assert any(line.startswith("constants") and "FAIL" in line for line in capsys.readouterr().out.splitlines())
    # A tampered copy fails at the manifest row.
    work = tmp_path / "w"
    shutil.copytree(folder, work)
    data = bytearray((work / "coordinator.onnx").read_bytes())
    data[-10] ^= 0xFF
    (work / "coordinator.onnx").write_bytes(bytes(data))
    assert not run_checks(work)
    assert "coordinator.onnx has a hash mismatch" in capsys.readouterr().out
    # A checkpoint that is not the exported one: the network rows are skipped, not passed.
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["export"]["checkpoint"]["sha256"] = "0" * 64
    shutil.copytree(folder, tmp_path / "w2")
    (tmp_path / "w2" / "manifest.json").write_text(json.dumps(manifest))
    assert run_checks(tmp_path / "w2", latency=False)
    out = capsys.readouterr().out
    assert any(line.startswith("denoiser") and "SKIP" in line and "sha256 differs" in line for line in out.splitlines())


def test_a_denoiser_only_folder_serves_the_evaluation(tiny_checkpoint, tmp_path):
    """The ablation weights the evaluation ships (``models/eval/weights/no_mcm``) hold a denoiser and a
    manifest only: they load as the sampler's functions through the add-on's Editor, equal to torch, with
    the checkpoint's normaliser and training recipe; the add-on's own loader still insists on a text encoder."""
    from models.eval.pipeline import find_weights, load_weights_networks
    from motionrefit_addon.core.normalize import Normalizer
    from motionrefit_addon.core.weights import WeightsError
    from tests.exporter.conftest import TINY_NORMALIZER

    folder = tmp_path / "no_mcm"
    assert main(["denoiser", "--checkpoints", str(tiny_checkpoint), "--out", str(folder)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == ["denoiser.onnx", "manifest.json"]
    with pytest.raises(WeightsError, match="text_encoder"):
        load_manifest(folder)
    nets = load_weights_networks(folder, "no_mcm", threads=1)
    assert nets.normalizer == Normalizer.from_dict(TINY_NORMALIZER) and nets.normalizer.root_relative
    assert nets.coordinator_grad_fn is None and nets.prediction == "x0"
    assert nets.provenance["step"] == 7 and nets.provenance["fixed_pairs_only"] is False
    ck, _ = networks.load_checkpoint(tiny_checkpoint)
    den, _ = networks.build_networks(ck)
    arrays = networks.real_like_denoiser_inputs(2, 2, NoiseSchedule())
    with torch.no_grad():
        ref = den(*[torch.from_numpy(a) for a in arrays]).numpy()
    assert np.abs(nets.denoise_fn(*arrays) - ref).max() <= 1e-4
    assert find_weights(tmp_path / "absent", folder) == {"no_mcm": folder}


def test_part_head_exports_with_the_denoiser(tmp_path, weights_copy, capsys):
    """A model-v2 checkpoint (denoiser with a part head): part_head.onnx joins the denoiser, matches torch,
    and the manifest lists the role and the parts' order."""
    import json

    torch = pytest.importorskip("torch")
    from exporter.networks import export_from_checkpoint
    from models.networks import Coordinator, Denoiser
    from tests.exporter.conftest import TINY_NORMALIZER
    from models.train import coordinator_config, denoiser_config, merge_config, save_checkpoint
    from motionrefit_addon.core.skeleton import EDIT_PARTS

    cfg = merge_config({"model": {"d_model": 32, "n_layers": 1, "n_heads": 2, "part_head": True},
                        "coordinator": {"d_model": 16, "n_layers": 1, "n_heads": 2}})
    torch.manual_seed(1)
    den, coord = Denoiser(denoiser_config(cfg)), Coordinator(coordinator_config(cfg))
    ck_dir = tmp_path / "ck"
    save_checkpoint({"config": cfg, "denoiser": den.state_dict(), "coordinator": coord.state_dict(),
                     "normalizer": TINY_NORMALIZER, "step": 3}, ck_dir)
    out = weights_copy                     # the shipped text encoder beside the new networks
    assert export_from_checkpoint(ck_dir, out, ["denoiser", "coordinator"])
    manifest = load_manifest(out, required=("denoiser", "part_head"))
    assert json.loads((out / "manifest.json").read_text())["constants"]["edit_parts"] == list(EDIT_PARTS)
    text = np.random.default_rng(0).standard_normal((3, 384)).astype(np.float32)
    got = open_session(manifest.files["part_head"].path).run(["parts"], {"text": text})[0]
    with torch.no_grad():
        want = torch.sigmoid(den.eval().part_logits(torch.from_numpy(text))).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert got.shape == (3, len(EDIT_PARTS))
    capsys.readouterr()
    assert main(["check", "--weights", str(out), "--checkpoints", str(ck_dir)]) == 0
    rows = {line.split()[0]: line.split()[1] for line in capsys.readouterr().out.splitlines() if line.strip()}
    assert rows["part_head"] == "PASS"
