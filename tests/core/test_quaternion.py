"""Quaternion helpers: round trips, composition, slerp, continuity (core/quaternion.py)."""
import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q


def random_quats(n, seed=0):
    rng = np.random.default_rng(seed)
    return Q.normalize(rng.normal(size=(n, 4)))


def test_identity_and_normalize():
    assert np.array_equal(Q.identity((2, 3)).shape, (2, 3, 4))
    assert np.allclose(Q.identity(()), [1, 0, 0, 0])
    q = Q.normalize(np.array([[2.0, 0, 0, 0], [0, 0, 3, 4]]))
    assert np.allclose(np.linalg.norm(q, axis=-1), 1)
    assert np.all(np.isfinite(Q.normalize(np.zeros(4))))


def test_matrix_round_trip_and_orthonormal():
    q = random_quats(500)
    m = Q.to_matrix(q)
    assert np.allclose(m @ np.swapaxes(m, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(m), 1.0)
    q2 = Q.from_matrix(m)
    assert np.all(q2[:, 0] >= 0)
    assert np.allclose(np.abs(np.sum(q * q2, -1)), 1.0, atol=1e-12)  # same rotation up to sign


def test_from_matrix_near_180_degrees():
    axes = Q.normalize(np.random.default_rng(3).normal(size=(50, 4)))[:, 1:]
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    q = Q.from_axis_angle(axes * (np.pi - 1e-7))
    q2 = Q.from_matrix(Q.to_matrix(q))
    assert np.allclose(Q.angle_between(q, q2), 0.0, atol=1e-6)


def test_axis_angle_round_trip():
    rng = np.random.default_rng(1)
    aa = rng.normal(size=(300, 3))
    aa *= (rng.uniform(0, np.pi - 1e-3, 300) / np.linalg.norm(aa, axis=-1))[:, None]
    assert np.allclose(Q.to_axis_angle(Q.from_axis_angle(aa)), aa, atol=1e-10)
    tiny = np.array([[1e-12, 0, 0], [0, 0, 0]])
    assert np.allclose(Q.to_axis_angle(Q.from_axis_angle(tiny)), tiny, atol=1e-15)


def test_rotate_matches_matrix_and_multiply_composes():
    a, b = random_quats(200, 1), random_quats(200, 2)
    v = np.random.default_rng(4).normal(size=(200, 3))
    assert np.allclose(Q.rotate(a, v), np.einsum("nij,nj->ni", Q.to_matrix(a), v))
    ab = Q.multiply(a, b)
    assert np.allclose(Q.rotate(ab, v), Q.rotate(a, Q.rotate(b, v)))  # b first, then a
    assert np.allclose(Q.to_matrix(ab), Q.to_matrix(a) @ Q.to_matrix(b))
    assert np.allclose(Q.multiply(a, Q.conjugate(a)), Q.identity((200,)), atol=1e-12)


def test_rotation_about_y_by_90_degrees():
    q = Q.from_axis_angle(np.array([0, np.pi / 2, 0]))
    assert np.allclose(Q.rotate(q, [0, 0, 1.0]), [1, 0, 0], atol=1e-12)  # +Z -> +X (right hand)


def test_slerp_endpoints_midpoint_and_shorter_arc():
    a, b = random_quats(100, 5), random_quats(100, 6)
    assert np.allclose(Q.angle_between(Q.slerp(a, b, 0.0), a), 0, atol=1e-6)
    assert np.allclose(Q.angle_between(Q.slerp(a, b, 1.0), b), 0, atol=1e-6)
    mid = Q.slerp(a, b, 0.5)
    assert np.allclose(Q.angle_between(a, mid), Q.angle_between(mid, b), atol=1e-9)
    assert np.allclose(2 * Q.angle_between(a, mid), Q.angle_between(a, b), atol=1e-9)
    # -b is the same rotation: slerp takes the shorter way either way
    assert np.allclose(Q.angle_between(Q.slerp(a, -b, 0.5), mid), 0, atol=1e-6)
    # nearly identical inputs do not produce NaN
    assert np.all(np.isfinite(Q.slerp(a, a + 1e-12, 0.3)))
    # per-element t
    t = np.linspace(0, 1, 100)
    out = Q.slerp(a, b, t)
    assert np.allclose(Q.angle_between(a, out), t * Q.angle_between(a, b), atol=1e-8)


def test_make_continuous_removes_sign_flips():
    rng = np.random.default_rng(7)
    aa = np.cumsum(rng.normal(scale=0.05, size=(200, 5, 3)), axis=0)
    q = Q.from_axis_angle(aa)
    flipped = q * rng.choice([-1.0, 1.0], size=(200, 5, 1))
    fixed = Q.make_continuous(flipped, axis=0)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], -1) >= 0)
    assert np.allclose(np.abs(np.sum(fixed * q, -1)), 1.0)
    with pytest.raises(AssertionError):
        assert np.all(np.sum(flipped[1:] * flipped[:-1], -1) >= 0)


def test_angle_between_known_value():
    a = Q.identity(())
    b = Q.from_axis_angle(np.array([0.3, 0, 0]))
    assert np.isclose(Q.angle_between(a, b), 0.3)
    assert np.isclose(Q.angle_between(a, -b), 0.3)
