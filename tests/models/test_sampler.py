"""The editing sampler with a tiny random-weight torch denoiser and coordinator."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models.networks import (Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig,  # noqa: E402
                             numpy_coordinator_grad_fn, numpy_denoise_fn)
from motionrefit_addon.core.canonical import canonicalize  # noqa: E402
from motionrefit_addon.core.normalize import Normalizer  # noqa: E402
from motionrefit_addon.core.sampler import Cancelled, blend_edit, edit_keypoints, edited_windows  # noqa: E402
from motionrefit_addon.core.settings import EditSettings  # noqa: E402
from motionrefit_addon.core.windows import window_starts  # noqa: E402

from tests.models.synthetic import SyntheticTripletSampler, synthetic_sequence  # noqa: E402


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    den = Denoiser(DenoiserConfig(d_model=32, n_layers=1, n_heads=2))
    coord = Coordinator(CoordinatorConfig(d_model=16, n_layers=1, n_heads=2))
    return numpy_denoise_fn(den), numpy_coordinator_grad_fn(coord)


@pytest.fixture(scope="module")
def normalizer():
    batch = SyntheticTripletSampler().sample(32, np.random.default_rng(0))
    return Normalizer.fit(np.concatenate([batch["edited"], batch["original"]]))


@pytest.fixture(scope="module")
def motion():
    return synthetic_sequence(44, seed=3)           # 3 windows at 10 fps


def _text(seed=0):
    v = np.random.default_rng(seed).standard_normal(384)
    return (v / np.linalg.norm(v)).astype(np.float32)


def test_output_shape_context_and_determinism(nets, normalizer, motion):
    den, coord = nets
    kw = dict(steps=6, coordinator_strength=0.05, coordinator_steps=2)
    a = edit_keypoints(motion, _text(), den, coord, normalizer, EditSettings(seed=7, **kw))
    b = edit_keypoints(motion, _text(), den, coord, normalizer, EditSettings(seed=7, **kw))
    c = edit_keypoints(motion, _text(), den, coord, normalizer, EditSettings(seed=8, **kw))
    assert a.shape == motion.shape and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    np.testing.assert_allclose(a[:2], motion[:2], atol=1e-5)     # window 0's context is the original


def test_uncond_row_is_batched_and_zero_text_and_guidance_zero_is_conditional(nets, normalizer, motion):
    den, _ = nets
    seen = []

    def spy(x_t, original, t, text, progress):
        assert x_t.shape == (2, 16, 84) and x_t.dtype == np.float32
        np.testing.assert_array_equal(x_t[0], x_t[1])
        assert np.all(text[1] == 0) and np.any(text[0] != 0)
        seen.append(float(t[0]))
        return den(x_t, original, t, text, progress)

    def garbage_uncond(x_t, original, t, text, progress):
        out = den(x_t, original, t, text, progress)
        out[1] = 123.0                                     # ignored when guidance == 0
        return out

    ref = edit_keypoints(motion, _text(), spy, None, normalizer, EditSettings(seed=1, steps=5, guidance=0.0))
    assert len(seen) == 3 * 5 and seen[:5] == [99.0, 74.0, 50.0, 25.0, 0.0]
    np.testing.assert_array_equal(
        ref, edit_keypoints(motion, _text(), garbage_uncond, None, normalizer, EditSettings(seed=1, steps=5, guidance=0.0)))

    def pre_guided(x_t, original, t, text, progress):      # cond + 2 (cond - uncond), computed here
        out = den(x_t, original, t, text, progress)
        out[0] = out[0] + 2.0 * (out[0] - out[1])
        return out

    np.testing.assert_allclose(
        edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(seed=1, steps=5, guidance=2.0)),
        edit_keypoints(motion, _text(), pre_guided, None, normalizer, EditSettings(seed=1, steps=5, guidance=0.0)), atol=1e-5)


def test_coordinator_guidance_changes_the_result_only_when_enabled(nets, normalizer, motion):
    den, coord = nets
    plain = edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(seed=2, steps=5))
    off = edit_keypoints(motion, _text(), den, coord, normalizer, EditSettings(seed=2, steps=5, coordinator_strength=0.0))
    on = edit_keypoints(motion, _text(), den, coord, normalizer, EditSettings(seed=2, steps=5, coordinator_strength=5.0))
    np.testing.assert_array_equal(plain, off)
    assert np.abs(plain - on).max() > 1e-4
    with pytest.raises(ValueError, match="coordinator_grad_fn"):
        edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(steps=2, coordinator_strength=1.0))


def test_temporal_edit_keeps_frames_outside_and_skips_untouched_windows(nets, normalizer):
    den, _ = nets
    motion = synthetic_sequence(72, seed=4)                # 5 windows
    mask = np.zeros(72, bool)
    mask[31:50] = True
    todo = edited_windows(72, mask)
    assert todo == [2, 3]                                  # new frames 30-43 and 44-57
    calls = []

    def counting(*args):
        calls.append(1)
        return den(*args)

    out = edit_keypoints(motion, _text(), counting, None, normalizer, EditSettings(seed=0, steps=4), edit_frames=mask)
    assert len(calls) == len(todo) * 4
    np.testing.assert_array_equal(out[~mask], motion[~mask])
    assert np.abs(out[mask] - motion[mask]).max() > 1e-3
    speed = np.linalg.norm(np.diff(out, axis=0), axis=-1).max(-1)
    full = edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(seed=0, steps=4))
    orig_speed = np.linalg.norm(np.diff(motion, axis=0), axis=-1).max(-1).max()
    gen_speed = np.linalg.norm(np.diff(full[31:50], axis=0), axis=-1).max(-1).max()
    # the cross-fades at frames 31 and 49 are no faster than the faster of the two motions
    assert speed[29:33].max() <= max(orig_speed, gen_speed) * 1.5
    with pytest.raises(ValueError, match="mask"):
        edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(steps=2), edit_frames=mask[:10])


def test_blend_edit_ramp_limits_speed():
    orig = synthetic_sequence(60, seed=5)
    mask = np.zeros(60, bool)
    mask[20:45] = True

    def top_speed(kp):
        return np.linalg.norm(np.diff(kp, axis=0), axis=-1).max()

    orig_max = top_speed(orig)
    for offset, bound in [(0.1, orig_max),                              # a ramp within the limit exists
                          (0.6, orig_max + 0.6 * np.pi / (2 * 9))]:     # best effort: the 8-frame cosine bound
        gen = orig + np.array([offset, 0.0, 0.0])                       # the edit moved the body sideways
        out = blend_edit(orig, gen, mask)
        np.testing.assert_array_equal(out[~mask], orig[~mask])
        np.testing.assert_allclose(out[28:37], gen[28:37])              # ramps are at most 8 frames
        assert top_speed(out) <= bound + 1e-9
        hard = np.where(mask[:, None, None], gen, orig)                 # the spike a hard cut would make
        assert top_speed(hard) > orig_max + 0.5 * offset


def test_progress_and_cancel(nets, normalizer, motion):
    den, _ = nets
    reports = []
    edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(steps=3), progress=lambda d, t: reports.append((d, t)))
    assert reports == [(i, 9) for i in range(1, 10)]

    class Flag:
        calls = 0

        def is_set(self):
            Flag.calls += 1
            return Flag.calls > 4

    with pytest.raises(Cancelled):
        edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(steps=3), cancel=Flag())


def test_windows_are_canonicalised_so_world_placement_does_not_matter(nets, normalizer, motion):
    den, _ = nets
    from motionrefit_addon.core.canonical import WindowFrame
    moved = WindowFrame(np.array([3.0, 0.0, -2.0]), 1.1).to_world(motion)
    a = edit_keypoints(motion, _text(), den, None, normalizer, EditSettings(seed=5, steps=4))
    b = edit_keypoints(moved, _text(), den, None, normalizer, EditSettings(seed=5, steps=4))
    np.testing.assert_allclose(canonicalize(a)[0], canonicalize(b)[0], atol=1e-4)
    assert window_starts(44) == [0, 14, 28]
