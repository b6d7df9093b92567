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
    np.testing.assert_array_equal(step[:, :ROOT_CHANNELS], 0.0)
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


# -- the rule wired into the sampler (core/sampler.py, coordinator_gradient="logit") ----------------------------
import pytest  # noqa: E402

from motionrefit_addon.core.normalize import Normalizer  # noqa: E402
from motionrefit_addon.core.sampler import edit_keypoints  # noqa: E402
from motionrefit_addon.core.schedulers import DDIMScheduler  # noqa: E402
from motionrefit_addon.core.settings import EditSettings  # noqa: E402
from motionrefit_addon.core.skeleton import NUM_KEYPOINTS  # noqa: E402

NORM = Normalizer(np.array([-1.0, -0.1, -1.0]), np.array([1.0, 1.9, 1.0]))


def _clip(frames=16, seed=3):
    """A smooth random keypoint sequence (metres, Y-up) of one model window."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.4, 0.4, (NUM_KEYPOINTS, 3)) + np.array([0.0, 0.9, 0.0])
    wave = 0.1 * np.sin(np.linspace(0, 3, frames))[:, None, None] * rng.standard_normal((1, NUM_KEYPOINTS, 3))
    return base[None] + wave


def _spies(events):
    """A channel-wise denoiser (no mixing between channels or frames) and a coordinator whose logit gradient is
    1 everywhere, both logging what they are asked."""
    def denoise(x_t, original, t, text, progress):
        events.append(("denoise", int(t[0]), np.array(x_t[0], np.float64)))
        return 0.5 * np.asarray(x_t, np.float32)

    def coord(x, t):
        events.append(("coord", int(t[0]), np.array(x[0], np.float64)))
        return np.zeros(1, np.float32), np.ones((1, 16, 84), np.float32)
    return denoise, coord


def _run(strength, gradient="logit", coordinator=True, steps=25, t_max=20):
    events = []
    den, coord = _spies(events)
    out = edit_keypoints(_clip(), np.zeros(384, np.float32), den, coord if coordinator else None, NORM,
                         EditSettings(seed=4, steps=steps, coordinator_strength=strength, coordinator_steps=5,
                                      coordinator_t_max=t_max), coordinator_gradient=gradient)
    return out, events


@pytest.mark.parametrize("gradient", ["logit", "probability"])
def test_strength_zero_is_exactly_no_coordinator(gradient):
    plain, _ = _run(0.0, gradient, coordinator=False)
    off, events = _run(0.0, gradient)
    np.testing.assert_array_equal(plain, off)
    assert not [e for e in events if e[0] == "coord"]
    on, _ = _run(2.0, gradient)
    assert np.abs(on - plain).max() > 1e-4


def test_v2_rule_guides_after_the_update_at_the_true_step_never_the_output():
    _, events = _run(2.0)
    timesteps = [int(t) for t in DDIMScheduler().set_timesteps(25)]
    prev = dict(zip(timesteps, timesteps[1:] + [-1]))
    coord_ts = [t for kind, t, _ in events if kind == "coord"]
    # the last 5 steps, each nudge at the step the window was just updated to, t_prev = -1 (the output) skipped
    assert coord_ts == [prev[t] for t in timesteps[-5:] if 0 <= prev[t] <= 20] == [12, 8, 4, 0]
    kinds = [kind for kind, _, _ in events]
    assert kinds[-1] == "denoise"                      # the output comes from a denoiser pass after the last nudge
    for i, (kind, t, x) in enumerate(events):
        if kind == "coord":
            nxt = events[i + 1]
            assert nxt[0] == "denoise" and nxt[1] == t      # asked about the window the denoiser sees next
    # t_max gates on the step guided: with t_max 4 only the nudges at 4 and 0 remain
    _, gated = _run(2.0, t_max=4)
    assert [t for kind, t, _ in gated if kind == "coord"] == [4, 0]


def test_v2_rule_never_moves_the_root_channels_or_the_context_frames():
    _, plain = _run(0.0, coordinator=False)
    _, guided = _run(3.0)
    den_plain = [x for kind, _, x in plain if kind == "denoise"]
    den_guided = [x for kind, _, x in guided if kind == "denoise"]
    assert len(den_plain) == len(den_guided) == 25
    moved = False
    for a, b in zip(den_plain, den_guided):
        d = b - a
        np.testing.assert_array_equal(d[:, :ROOT_CHANNELS], 0.0)    # pelvis channels: as unguided, exactly
        np.testing.assert_array_equal(d[:2], 0.0)                   # the 2 clean context frames
        moved |= bool(np.abs(d[2:, ROOT_CHANNELS:]).max() > 1e-6)
    assert moved
    # the step is the smoothed gradient times strength * sqrt(1 - alpha_bar[t_prev]) (at t_prev = 12 here; a
    # gradient of 1 tapers towards the clean context frames, which never move)
    i = next(k for k, (kind, t, _) in enumerate(guided) if kind == "coord")
    x_asked, x_next = guided[i][2], guided[i + 1][2]
    g = np.ones((16, 84))
    g[:2] = 0.0
    want = 3.0 * np.sqrt(1.0 - SCHEDULE.alpha_bar[12]) * smooth_over_time(g)[2:, ROOT_CHANNELS:]
    np.testing.assert_allclose((x_next - x_asked)[2:, ROOT_CHANNELS:], want, rtol=1e-5)


def test_sampler_refuses_an_unknown_gradient_convention():
    with pytest.raises(ValueError, match="coordinator_gradient"):
        _run(1.0, gradient="sigmoid")


def test_v2_rule_on_variations_equals_each_single_edit():
    """N candidates are nudged in one coordinator call (batch N), each exactly as its own single edit."""
    from motionrefit_addon.core.sampler import edit_keypoints_batch

    calls = []

    def denoise(x_t, original, t, text, progress):
        return 0.5 * np.asarray(x_t, np.float32)

    def coord(x, t):
        calls.append(x.shape[0])
        g = np.sin(np.arange(16 * 84).reshape(16, 84) * 0.37)[None] * (1.0 + np.asarray(x)[:, :1, :1])
        return np.zeros(x.shape[0], np.float32), g.astype(np.float32)

    settings = EditSettings(seed=4, steps=10, coordinator_strength=2.0, coordinator_steps=4, coordinator_t_max=20)
    batch = edit_keypoints_batch(_clip(), np.zeros(384, np.float32), denoise, coord, NORM, settings, 3,
                                 coordinator_gradient="logit")
    assert calls and set(calls) == {3}
    for i in range(3):
        single = edit_keypoints(_clip(), np.zeros(384, np.float32), denoise, coord, NORM, settings.variation(i),
                                coordinator_gradient="logit")
        np.testing.assert_allclose(batch[i], single, atol=1e-6)
