"""Denoiser and coordinator: shapes, sizes, explicit attention, the coordinator's gradient."""
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models.networks import (Coordinator, CoordinatorConfig, CoordinatorGuidance, Denoiser,  # noqa: E402
                             DenoiserConfig, count_parameters, coordinator_score_and_grad)


def test_default_sizes_and_shapes():
    torch.manual_seed(0)
    den, coord = Denoiser(), Coordinator()
    assert 3.0e6 < count_parameters(den) < 4.0e6          # d=256, 4 layers, 4 heads (cpu-budget.md)
    x = torch.randn(3, 16, 84)
    out = den(x, torch.randn(3, 16, 84), torch.tensor([0.0, 50.0, 99.0]), torch.randn(3, 384), torch.rand(3))
    assert out.shape == (3, 16, 84)
    assert coord(x, torch.zeros(3)).shape == (3,)


def test_config_rejects_unknown_keys():
    with pytest.raises(ValueError, match="d_modle"):
        DenoiserConfig.from_dict({"d_modle": 64})
    assert CoordinatorConfig.from_dict({"d_model": 32}).d_model == 32


def test_text_and_original_change_the_output():
    torch.manual_seed(1)
    den = Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2)).eval()
    x, o, t, p = torch.randn(1, 16, 84), torch.randn(1, 16, 84), torch.tensor([5.0]), torch.tensor([0.3])
    base = den(x, o, t, torch.zeros(1, 384), p)
    assert not torch.allclose(base, den(x, o, t, torch.randn(1, 384), p))
    assert not torch.allclose(base, den(x, torch.randn(1, 16, 84), t, torch.zeros(1, 384), p))
    assert not torch.allclose(base, den(x, o, t, torch.zeros(1, 384), torch.tensor([0.8])))


def test_coordinator_gradient_matches_finite_differences_and_traces_without_sdpa():
    from torch.fx.experimental.proxy_tensor import make_fx
    torch.manual_seed(2)
    coord = Coordinator(CoordinatorConfig(d_model=32, n_layers=1, n_heads=2)).double().eval()
    x, t = torch.randn(1, 16, 84, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    prob, grad = coordinator_score_and_grad(coord, x, t)
    assert torch.allclose(prob, torch.sigmoid(coord(x, t)))
    for idx in [(0, 3, 5), (0, 15, 80)]:
        e = torch.zeros_like(x)
        e[idx] = 1e-6
        with torch.no_grad():
            fd = (torch.sigmoid(coord(x + e, t)) - torch.sigmoid(coord(x - e, t))) / 2e-6
        assert float(fd) == pytest.approx(float(grad[idx].detach()), rel=1e-5, abs=1e-10)
    graph = make_fx(CoordinatorGuidance(coord))(x, t)
    ops = {str(n.target) for n in graph.graph.nodes if n.op == "call_function"}
    assert not any("scaled_dot_product" in op for op in ops)
    p2, g2 = graph(x, t)
    assert torch.allclose(g2, grad)


def test_logit_gradient_is_the_probability_gradient_over_p_times_1_minus_p():
    torch.manual_seed(0)
    coord = Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2)).eval()
    x, t = torch.randn(3, 16, 84), torch.tensor([0.0, 5.0, 20.0])
    p, g_prob = coordinator_score_and_grad(coord, x, t)
    p2, g_logit = coordinator_score_and_grad(coord, x, t, of="logit")
    torch.testing.assert_close(p, p2)
    torch.testing.assert_close(g_prob, g_logit * (p * (1 - p))[:, None, None], rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="logit"):
        coordinator_score_and_grad(coord, x, t, of="score")
