"""One common test for every scheduler of core/schedulers (as diffusers tests its schedulers), plus what is
particular to each kind."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from motionrefit_addon.core.diffusion import NoiseSchedule
from motionrefit_addon.core.schedulers import SCHEDULERS, DDIMScheduler, DDPMScheduler, make_scheduler

STEPS = {"ddim": 25, "ddpm": None}     # the number of steps each kind is run with


@pytest.fixture(params=sorted(SCHEDULERS))
def scheduler(request):
    return make_scheduler(request.param, NoiseSchedule())


class TestEveryScheduler:
    def test_timesteps_descend_from_the_noisiest_to_zero(self, scheduler):
        ts = scheduler.set_timesteps(STEPS[scheduler.kind])
        assert ts is scheduler.timesteps and ts.dtype == np.int64
        assert ts[0] == scheduler.schedule.num_steps - 1 and ts[-1] == 0 and np.all(np.diff(ts) < 0)
        assert [scheduler.previous_timestep(t) for t in ts] == [int(t) for t in ts[1:]] + [-1]

    def test_an_exact_x0_prediction_lands_on_x0(self, scheduler):
        rng = np.random.default_rng(1)
        target = rng.uniform(-1, 1, (16, 84))
        x = rng.standard_normal((16, 84))
        for t in scheduler.set_timesteps(STEPS[scheduler.kind]):
            x = scheduler.step(target, t, x, rng)
        np.testing.assert_allclose(x, target, atol=1e-9)

    def test_a_step_keeps_the_forward_marginal(self, scheduler):
        """Given the true x0, x_t ~ q(x_t | x0) stepped once is distributed as q(x_prev | x0): mean
        sqrt(ab') x0, variance 1 - ab' (DDIM deterministically, DDPM by sampling the posterior)."""
        s = scheduler.schedule
        ts = scheduler.set_timesteps(STEPS[scheduler.kind])
        rng = np.random.default_rng(2)
        x0 = np.full((200_000,), 0.4)
        for t in (int(ts[1]), int(ts[len(ts) // 2])):
            x_t = s.q_sample(x0, t, rng.standard_normal(x0.shape))
            prev = scheduler.step(x0, t, x_t, rng)
            ab_prev = s.alpha_bar[scheduler.previous_timestep(t)]
            assert prev.mean() == pytest.approx(np.sqrt(ab_prev) * 0.4, abs=5e-3)
            assert prev.var() == pytest.approx(1.0 - ab_prev, rel=2e-2, abs=1e-3)

    def test_steps_are_deterministic_for_a_seed_and_only_stochastic_kinds_draw(self, scheduler):
        scheduler.set_timesteps(STEPS[scheduler.kind])
        t = int(scheduler.timesteps[3])
        x0, x_t = np.random.default_rng(3).standard_normal((2, 16, 84))
        a, b = np.random.default_rng(9), np.random.default_rng(9)
        np.testing.assert_array_equal(scheduler.step(x0, t, x_t, a), scheduler.step(x0, t, x_t, b))
        untouched = np.random.default_rng(9)
        drew = a.bit_generator.state != untouched.bit_generator.state
        assert drew == scheduler.stochastic


def test_a_ddim_copy_has_its_own_timesteps():
    """The sampler works on a copy (the evaluation runs many edits in lock-step on one scheduler)."""
    scheduler = DDIMScheduler()
    scheduler.set_timesteps(25)
    other = copy.copy(scheduler)
    other.set_timesteps(5)
    assert len(scheduler.timesteps) == 25 and scheduler.previous_timestep(99) == 95
    assert len(other.timesteps) == 5 and other.previous_timestep(99) == 74


def test_unknown_kind_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown sampler kind 'euler': use one of ddim, ddpm"):
        make_scheduler("euler", NoiseSchedule())


def test_ddim_step_counts():
    s = DDIMScheduler()
    assert len(s.set_timesteps(1)) == 1 and len(s.set_timesteps(100)) == 100
    for bad in (0, 101):
        with pytest.raises(ValueError, match="sampling steps must be in 1..100"):
            s.set_timesteps(bad)


def test_ddpm_visits_every_step_and_its_posterior_works_on_torch_tensors():
    s = DDPMScheduler()
    with pytest.raises(ValueError, match="every one of the schedule's 100 steps"):
        s.set_timesteps(25)
    assert len(s.set_timesteps(100)) == 100
    with pytest.raises(ValueError, match="pass rng"):
        s.step(np.zeros(3), 5, np.zeros(3))
    np.testing.assert_array_equal(s.step(np.ones(3), 0, np.zeros(3)), np.ones(3))   # t = 0: x0 itself
    torch = pytest.importorskip("torch")
    x0, x_t = np.random.default_rng(4).standard_normal((2, 16, 84))
    mean_np = s.posterior_mean(x0, 40, x_t)
    mean_torch = s.posterior_mean(torch.from_numpy(x0), 40, torch.from_numpy(x_t))
    np.testing.assert_array_equal(mean_torch.numpy(), mean_np)
    assert s.posterior_std(0) == 0.0 and 0.0 < s.posterior_std(40) < 1.0
