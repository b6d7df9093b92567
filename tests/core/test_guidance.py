"""Model v2's coordinator guidance rule (core/guidance.py)."""
import numpy as np

from motionrefit_addon.core.diffusion import NoiseSchedule
from motionrefit_addon.core.guidance import ROOT_CHANNELS, coordinator_nudge, smooth_over_time

SCHEDULE = NoiseSchedule()


def _fixed_grad(g):
    calls = []

    def fn(x, t):
        calls.append((x.copy(), t.copy()))
        return np.zeros(1, np.float32), g[None].astype(np.float32)
    return fn, calls


def test_smoothing_keeps_constants_and_damps_white_noise():
    const = np.full((16, 3), 2.5)
    np.testing.assert_allclose(smooth_over_time(const), const)
    noise = np.random.default_rng(0).standard_normal((16, 84))
    rough = lambda a: (np.diff(a, axis=0) ** 2).sum() / (a ** 2).sum()  # noqa: E731
    assert rough(noise) > 1.5 and rough(smooth_over_time(noise)) < 0.3 * rough(noise)


def test_nudge_follows_the_logit_gradient_at_the_true_step_and_leaves_root_and_context():
    g = np.random.default_rng(1).standard_normal((16, 84))
    fn, calls = _fixed_grad(g)
    x = np.random.default_rng(2).standard_normal((16, 84))
    out, guided = coordinator_nudge(x, 8, fn, SCHEDULE, 1.0, context=2, t_max=20)
    assert guided and calls[0][1][0] == 8.0                       # asked at the step the window is at
    np.testing.assert_allclose(calls[0][0][0], x, atol=1e-6)      # about the window itself
    step = out - x
    np.testing.assert_array_equal(step[:2], 0.0)                  # context frames untouched
    np.testing.assert_array_equal(step[:, list(ROOT_CHANNELS)], 0.0)
    assert np.sum(step[2:, 3:] * g[2:, 3:]) > 0                   # uphill on the logit
    # the step fades with the noise level: smaller at t = 4 than at t = 16
    small, _ = coordinator_nudge(x, 4, fn, SCHEDULE, 1.0, context=2, t_max=20)
    large, _ = coordinator_nudge(x, 16, fn, SCHEDULE, 1.0, context=2, t_max=20)
    assert np.abs(small - x).max() < np.abs(large - x).max()


def test_no_nudge_on_the_output_above_t_max_or_at_strength_zero():
    fn, calls = _fixed_grad(np.ones((16, 84)))
    x = np.zeros((16, 84))
    for t_prev, strength in ((-1, 1.0), (30, 1.0), (8, 0.0)):
        out, guided = coordinator_nudge(x, t_prev, fn, SCHEDULE, strength, context=2, t_max=20)
        assert not guided and np.array_equal(out, x)
    assert not calls
