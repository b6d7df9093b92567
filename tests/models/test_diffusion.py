"""The noise schedule and DDIM conversions (numpy only)."""
import numpy as np
import pytest

from motionrefit_addon.core.diffusion import NUM_STEPS, NoiseSchedule


def test_cosine_schedule_reaches_noise_and_linear_does_not():
    cos = NoiseSchedule()
    assert cos.num_steps == NUM_STEPS == 100
    assert cos.alpha_bar[-1] < 1e-5                      # ~pure noise at t = T-1
    assert cos.alpha_bar[0] > 0.999                      # ~clean at t = 0
    assert np.all(np.diff(cos.alpha_bar) < 0)
    lin = NoiseSchedule(kind="linear")                    # the reference's schedule, for comparison
    assert lin.alpha_bar[-1] == pytest.approx(0.3636, abs=1e-3)


def test_unknown_kind_is_a_clear_error():
    with pytest.raises(ValueError, match="cosine"):
        NoiseSchedule(kind="quadratic")


def test_q_sample_and_conversions_round_trip():
    s = NoiseSchedule()
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (5, 16, 84))
    eps = rng.standard_normal((5, 16, 84))
    t = np.array([0, 10, 50, 90, 98])
    x_t = s.q_sample(x0, t, eps)
    np.testing.assert_allclose(s.x0_from_eps(x_t, t, eps), x0, atol=1e-8)
    np.testing.assert_allclose(s.eps_from_x0(x_t, t, x0), eps, atol=1e-8)
    np.testing.assert_allclose(s.x0_from_prediction(x_t, t, eps, "eps"), x0, atol=1e-8)
    with pytest.raises(ValueError, match="prediction target"):
        s.x0_from_prediction(x_t, t, eps, "v")


def test_schedule_rejects_a_step_count_below_one():
    with pytest.raises(ValueError, match="num_steps must be a whole number of at least 1, got -5"):
        NoiseSchedule.from_dict({"num_steps": -5})


def test_schedule_dict_round_trip():
    s = NoiseSchedule(num_steps=50, kind="linear")
    assert NoiseSchedule.from_dict(s.to_dict()).alpha_bar.tolist() == s.alpha_bar.tolist()
