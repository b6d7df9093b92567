"""Model v2's normaliser layout: the pelvis's ground-plane channels as per-frame velocities."""
import numpy as np
import pytest

from motionrefit_addon.core.canonical import canonicalize
from motionrefit_addon.core.normalize import ROOT_GROUND_CHANNELS, Normalizer
from motionrefit_addon.core.sampler import edit_keypoints
from motionrefit_addon.core.settings import EditSettings
from tests.models.synthetic import synthetic_sequence


def _windows(n=6, seed=0):
    seq = synthetic_sequence(16 * n, seed=seed)
    return np.stack([canonicalize(seq[16 * i:16 * (i + 1)])[0] for i in range(n)])


def test_round_trip_and_channels_are_pelvis_displacements():
    w = _windows()
    norm = Normalizer.fit(w, root_velocity=True)
    assert norm.kind == "root_velocity_minmax" and norm.root_relative and norm.root_velocity
    layout = Normalizer.to_layout(w, True, True)
    np.testing.assert_allclose(layout[:, 1:, 0, 0], np.diff(w[:, :, 0, 0], axis=1), atol=1e-12)
    np.testing.assert_allclose(layout[:, 1:, 0, 2], np.diff(w[:, :, 0, 2], axis=1), atol=1e-12)
    np.testing.assert_allclose(layout[:, :, 0, 1], w[:, :, 0, 1])          # height stays absolute
    np.testing.assert_allclose(norm.decode(norm.encode(w)), w, atol=1e-5)
    assert Normalizer.from_dict(norm.to_dict()) == norm


def test_velocity_channels_resolve_the_root_far_finer_than_absolute_positions():
    w = _windows()
    vel, absolute = Normalizer.fit(w, root_velocity=True), Normalizer.fit(w)
    ratio = absolute.metres_per_unit() / vel.metres_per_unit()
    assert np.all(ratio[list(ROOT_GROUND_CHANNELS)] > 5)      # metres per unit: 5x finer or better
    others = [c for c in range(84) if c not in ROOT_GROUND_CHANNELS]
    np.testing.assert_allclose(ratio[others], 1.0)            # every other channel unchanged


def test_frame_axis_is_required_and_layout_rules_are_checked():
    w = _windows(2)
    norm = Normalizer.fit(w, root_velocity=True)
    with pytest.raises(ValueError, match="frame axis"):
        norm.encode(w[0, 0])
    with pytest.raises(ValueError, match="pelvis-relative"):
        Normalizer((-1.0,) * 84, (1.0,) * 84, root_relative=False, root_velocity=True)


def test_sampler_with_an_identity_model_returns_the_original_under_the_velocity_layout():
    """x0 prediction = the original window's features: every window (source context for window 0, generated
    context after it) must reproduce the source, so the velocity layout is consistent with the sampler's
    context handling and window frames."""
    seq = synthetic_sequence(60, seed=3)
    every = np.stack([canonicalize(seq[s:s + 16])[0] for s in range(len(seq) - 15)])
    norm = Normalizer.fit(every, root_velocity=True)      # every window inside [-1, 1] (no clamping)

    def identity(x_t, original, t, text, progress):
        return original

    out = edit_keypoints(seq, np.zeros(384, np.float32), identity, None, norm, EditSettings(steps=5, guidance=0.0, seed=0))
    np.testing.assert_allclose(out, seq, atol=1e-4)
