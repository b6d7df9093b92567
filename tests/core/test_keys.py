"""core.keys: the key reducer's error bound, its curve model (Blender's Bézier with third-length handles) and
the shape-preserving Bézier split, checked against independent evaluations (no bpy)."""
from __future__ import annotations

import numpy as np
import pytest

from motionrefit_addon.core import keys as K
from motionrefit_addon.core import quaternion as Q


def _bezier_curve_at(frames, p0, p1, p2, p3):
    """An independent evaluation of a Bézier F-curve segment: solve x(t) = frame by bisection, return y(t)."""
    out = []
    for f in frames:
        lo, hi = 0.0, 1.0
        for _ in range(80):
            t = 0.5 * (lo + hi)
            x = (1 - t) ** 3 * p0[0] + 3 * (1 - t) ** 2 * t * p1[0] + 3 * (1 - t) * t ** 2 * p2[0] + t ** 3 * p3[0]
            lo, hi = (t, hi) if x < f else (lo, t)
        t = 0.5 * (lo + hi)
        out.append((1 - t) ** 3 * p0[1] + 3 * (1 - t) ** 2 * t * p1[1] + 3 * (1 - t) * t ** 2 * p2[1] + t ** 3 * p3[1])
    return np.array(out)


def _smooth_rotations(rng, bones, frames, noise=0.0002):
    t = frames / 30.0
    aa = np.stack([np.sin(t[:, None] * rng.uniform(1, 6, 3) + rng.uniform(0, 6, 3)) * 0.7 for _ in range(bones)])
    return aa + rng.normal(0, noise, aa.shape)


@pytest.mark.parametrize("mode", ["QUATERNION", "XYZ", "ZXY", "AXIS_ANGLE"])
@pytest.mark.parametrize("tolerance", [0.1, 0.5, 2.0])
def test_reduced_rotations_stay_within_the_tolerance_at_every_frame(mode, tolerance):
    rng = np.random.default_rng(7)
    frames = np.arange(1, 151, dtype=float)
    aa = _smooth_rotations(rng, 12, frames)
    q = Q.make_continuous(Q.from_axis_angle(aa), axis=1)
    if mode == "QUATERNION":
        values = q
    elif mode == "AXIS_ANGLE":      # away from the zero rotation, where an axis-angle's axis is undefined
        aa = aa + np.array([1.2, 0.0, 0.0])
        q = Q.from_axis_angle(aa)
        angle = np.linalg.norm(aa, axis=-1, keepdims=True)
        values = np.concatenate([angle, aa / angle], axis=-1)
    else:
        values = aa          # Euler angles: any smooth angles are a valid curve
    C = values.shape[-1]
    for shared, fit in ((False, True), (True, False)):
        reduced = K.reduce_keys(frames, values, K.channel_error(mode), tolerance, shared=shared, fit=fit)
        # independent check: each curve's Hermite spline through its own keys, posed like Blender poses the bone
        for b in range(len(values)):
            approx = np.empty_like(values[b])
            for c in range(C):
                keep = np.flatnonzero(reduced.keep[b, :, c])
                assert keep[0] == 0 and keep[-1] == len(frames) - 1
                approx[:, c] = K.hermite(frames, frames[keep], values[b, keep, c:c + 1],
                                         reduced.slopes[b, keep, c:c + 1])[:, 0]
            err = K.rotation_error_deg(K.mode_quaternions(approx, mode), K.mode_quaternions(values[b], mode))
            assert err.max() <= tolerance + 1e-9
            assert err.max() == pytest.approx(reduced.max_error[b], abs=1e-9)
            if shared:
                assert (reduced.keep[b] == reduced.keep[b, :, :1]).all()
        # smooth motion needs far fewer keys than frames
        assert (reduced.key_count < len(frames) * C / 2).all()
        # a tighter tolerance needs more keys
        tighter = K.reduce_keys(frames, values, K.channel_error(mode), tolerance / 4, shared=shared, fit=fit)
        assert tighter.key_count.sum() > reduced.key_count.sum()


def test_locations_in_cm_and_pinned_frames():
    rng = np.random.default_rng(3)
    frames = np.arange(0, 90, dtype=float)
    loc = np.cumsum(rng.normal(0, 0.3, (4, 90, 3)), axis=1)          # armature units
    pinned = np.zeros((4, 90), dtype=bool)
    pinned[:, 45] = True
    fixed = np.zeros((4, 90), dtype=bool)
    fixed[:, 0] = True
    prior = K.data_slopes(frames, loc)
    prior[:, 0] = 0.25                                                 # e.g. the source's tangent at a seam
    reduced = K.reduce_keys(frames, loc, K.channel_error("location", cm_per_unit=2.0), 0.5, pinned=pinned,
                            slopes=prior, fixed_slopes=fixed)
    assert reduced.keep[:, 45].all()
    np.testing.assert_allclose(reduced.slopes[:, 0], 0.25, atol=1e-9)
    for b in range(4):
        approx = np.stack([K.hermite(frames, frames[reduced.keep[b, :, c]], loc[b, reduced.keep[b, :, c], c:c + 1],
                                     reduced.slopes[b, reduced.keep[b, :, c], c:c + 1])[:, 0] for c in range(3)], -1)
        assert (np.linalg.norm(approx - loc[b], axis=-1) * 2.0).max() <= 0.5 + 1e-9


def test_zero_tolerance_keeps_every_frame_that_is_not_exactly_on_the_curve():
    frames = np.arange(10, dtype=float)
    values = np.sin(frames)[None, :, None]
    reduced = K.reduce_keys(frames, values, K.channel_error("scalar"), 0.0)
    assert reduced.keep.all() and reduced.max_error.max() == 0.0
    line = (2.0 * frames + 1.0)[None, :, None]                       # a straight line is exact with two keys
    assert K.reduce_keys(frames, line, K.channel_error("scalar"), 1e-12).key_count.tolist() == [2]


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="tolerance"):
        K.reduce_keys(np.arange(3.0), np.zeros((1, 3, 1)), K.channel_error("scalar"), -1.0)
    with pytest.raises(ValueError, match="increase"):
        K.reduce_keys(np.array([0.0, 2.0, 1.0]), np.zeros((1, 3, 1)), K.channel_error("scalar"), 0.1)
    with pytest.raises(ValueError, match="kind"):
        K.channel_error("SCALE")


def test_hermite_is_the_bezier_curve_with_third_length_handles():
    frames = np.array([0.0, 7.0, 20.0, 26.0])
    values = np.array([[0.0], [1.5], [-0.5], [0.2]])
    slopes = np.array([[0.3], [-0.1], [0.05], [0.4]])
    left, right = K.bezier_handles(frames, values, slopes)
    x = np.linspace(0.0, 26.0, 261)
    want = np.concatenate([_bezier_curve_at(x[(x >= a) & ((x < b) | (b == 26.0))], (a, values[i, 0]), right[i, 0],
                                            left[i + 1, 0], (b, values[i + 1, 0]))
                           for i, (a, b) in enumerate(zip(frames[:-1], frames[1:]))])
    np.testing.assert_allclose(K.hermite(x, frames, values, slopes)[:, 0], want, atol=1e-9)


def test_split_bezier_keeps_the_shape():
    p0, p1, p2, p3 = np.array([10.0, 1.0]), np.array([18.0, 3.0]), np.array([20.0, -2.0]), np.array([40.0, 0.5])
    a, d, mid, e, c = K.split_bezier(p0, p1, p2, p3, 23.0)
    assert mid[0] == 23.0
    x_left, x_right = np.linspace(10.0, 23.0, 40), np.linspace(23.0, 40.0, 40)
    np.testing.assert_allclose(_bezier_curve_at(x_left, p0, a, d, mid), _bezier_curve_at(x_left, p0, p1, p2, p3),
                               atol=1e-9)
    np.testing.assert_allclose(_bezier_curve_at(x_right, mid, e, c, p3), _bezier_curve_at(x_right, p0, p1, p2, p3),
                               atol=1e-9)
    # the cut handles keep their directions
    assert np.cross(a - p0, p1 - p0) == pytest.approx(0.0, abs=1e-9) and np.cross(c - p3, p2 - p3) == pytest.approx(0.0, abs=1e-9)
    # overlong handles are first shortened as Blender does (so the frame never runs backwards)
    q1, q2 = K.correct_bezier_segment(p0, (45.0, 3.0), (5.0, 0.0), p3)
    assert (q1[0] - p0[0]) + (p3[0] - q2[0]) == pytest.approx(p3[0] - p0[0])


def test_rotation_error_is_accurate_for_tiny_angles():
    q = Q.from_axis_angle(np.array([0.3, -0.2, 0.9]))
    tiny = Q.multiply(q, Q.from_axis_angle(np.array([1e-7, 0.0, 0.0])))
    assert K.rotation_error_deg(q, tiny) == pytest.approx(np.degrees(1e-7), rel=1e-3)
    assert K.rotation_error_deg(q, -tiny) == pytest.approx(np.degrees(1e-7), rel=1e-3)   # q and -q: one rotation


def test_blender_rotation_modes():
    e = np.array([0.3, -0.7, 1.1])
    rx, ry, rz = (Q.from_axis_angle(np.eye(3)[i] * e[i]) for i in range(3))
    np.testing.assert_allclose(K.euler_to_quaternion(e, "XYZ"), Q.multiply(rz, Q.multiply(ry, rx)), atol=1e-12)
    np.testing.assert_allclose(K.mode_quaternions(np.array([0.0, 0.0, 0.0, 0.0]), "QUATERNION"), [1, 0, 0, 0])
    with pytest.raises(ValueError, match="rotation mode"):
        K.mode_quaternions(e, "XXY")
