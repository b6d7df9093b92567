"""Unit-quaternion helpers, vectorised over leading axes.

Convention everywhere in the project: quaternions are ``(..., 4)`` float arrays in
**(w, x, y, z)** order (Blender's order), representing active rotations that act on
column vectors: ``v' = q v q*``. Rotation matrices are ``(..., 3, 3)`` acting on column
vectors (``v' = R @ v``).
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "identity", "normalize", "multiply", "conjugate", "rotate", "to_matrix", "from_matrix",
    "from_axis_angle", "to_axis_angle", "slerp", "make_continuous", "angle_between",
]


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape, ``shape + (4,)``."""
    q = np.zeros(tuple(shape) + (4,), dtype=np.float64)
    q[..., 0] = 1.0
    return q


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.maximum(n, 1e-12)


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def conjugate(q: np.ndarray) -> np.ndarray:
    q = np.array(q, dtype=np.float64, copy=True)
    q[..., 1:] *= -1.0
    return q


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` to rotation matrices ``(..., 3, 3)``."""
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack([
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` with ``w >= 0``.

    Uses the numerically stable branch per element (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = m00 + m11 + m22
    q = np.empty((m.shape[0], 4))
    # Candidate 4*component^2 values; pick the largest for stability.
    cand = np.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    best = np.argmax(cand, axis=1)
    s = np.sqrt(np.maximum(cand[np.arange(len(best)), best], 1e-18)) * 2.0  # = 4 * component
    i = best == 0
    q[i, 0] = 0.25 * s[i]
    q[i, 1] = (m[i, 2, 1] - m[i, 1, 2]) / s[i]
    q[i, 2] = (m[i, 0, 2] - m[i, 2, 0]) / s[i]
    q[i, 3] = (m[i, 1, 0] - m[i, 0, 1]) / s[i]
    i = best == 1
    q[i, 0] = (m[i, 2, 1] - m[i, 1, 2]) / s[i]
    q[i, 1] = 0.25 * s[i]
    q[i, 2] = (m[i, 0, 1] + m[i, 1, 0]) / s[i]
    q[i, 3] = (m[i, 0, 2] + m[i, 2, 0]) / s[i]
    i = best == 2
    q[i, 0] = (m[i, 0, 2] - m[i, 2, 0]) / s[i]
    q[i, 1] = (m[i, 0, 1] + m[i, 1, 0]) / s[i]
    q[i, 2] = 0.25 * s[i]
    q[i, 3] = (m[i, 1, 2] + m[i, 2, 1]) / s[i]
    i = best == 3
    q[i, 0] = (m[i, 1, 0] - m[i, 0, 1]) / s[i]
    q[i, 1] = (m[i, 0, 2] + m[i, 2, 0]) / s[i]
    q[i, 2] = (m[i, 1, 2] + m[i, 2, 1]) / s[i]
    q[i, 3] = 0.25 * s[i]
    q = normalize(q)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def from_axis_angle(aa: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (axis * angle, radians) to quaternions ``(..., 4)``."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, stable near zero
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle ** 2 / 48.0)
    return np.concatenate([np.cos(half), aa * k], axis=-1)


def to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` to rotation vectors ``(..., 3)`` with angle in ``[0, pi]``."""
    q = normalize(q)
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-8, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * k


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``a`` (t=0) to ``b`` (t=1) along the shorter arc.

    ``t`` broadcasts against the leading shape of ``a``/``b`` (shape ``(...)`` or ``(..., 1)``)."""
    a = normalize(a)
    b = normalize(b)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim == a.ndim - 1 or t.ndim == 0:
        t = t[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-6
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` (time) so consecutive quaternions have a non-negative dot product.

    Vectorised: a quaternion's flip is the running product of the signs of its neighbours' dot products."""
    q = np.moveaxis(np.array(q, dtype=np.float64, copy=True), axis, 0)
    if q.shape[0] >= 2:
        signs = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)
        q[1:] *= np.cumprod(signs, axis=0)[..., None]
    return np.moveaxis(q, 0, axis)


def from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Euler angles ``(..., n)`` in radians, ``angles[..., k]`` about axis ``order[k]`` (e.g. ``"ZXY"``), to
    wxyz quaternions ``(..., 4)`` with ``R = R_order[0] @ R_order[1] @ ...`` (the first axis outermost).

    BVH channels are in this convention; a Blender rotation mode ``"XYZ"`` (X applied first: ``Rz Ry Rx``) is
    ``from_euler(euler[..., [2, 1, 0]], "ZYX")``."""
    angles = np.asarray(angles, dtype=np.float64)
    q = identity(angles.shape[:-1])
    for k, name in enumerate(order):
        axis = np.zeros(3)
        axis["XYZ".index(name)] = 1.0
        q = multiply(q, from_axis_angle(angles[..., k:k + 1] * axis))
    return q


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """The inverse of :func:`from_euler` for three distinct axes: rotation matrices ``(..., 3, 3)`` to
    angles ``(..., 3)`` in radians about ``order[0]``, ``order[1]``, ``order[2]`` with
    ``R = R_order[0] @ R_order[1] @ R_order[2]``; the middle angle in [-pi/2, pi/2] (at gimbal lock the
    last angle is 0)."""
    if len(order) != 3 or len(set(order)) != 3 or set(order) - set("XYZ"):
        raise ValueError(f"matrix_to_euler needs three distinct axes such as 'ZXY', got {order!r}")
    m = np.asarray(m, dtype=np.float64)
    i, j, k = ("XYZ".index(c) for c in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0        # +1 for XYZ, YZX, ZXY; -1 for the others
    b = np.arcsin(np.clip(s * m[..., i, k], -1.0, 1.0))
    regular = np.cos(b) > 1e-9
    a = np.where(regular, np.arctan2(-s * m[..., j, k], m[..., k, k]), np.arctan2(s * m[..., k, j], m[..., j, j]))
    c = np.where(regular, np.arctan2(-s * m[..., i, j], m[..., i, i]), 0.0)
    return np.stack([a, b, c], axis=-1)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of ``a^-1 b``, shape ``(...)``."""
    d = np.abs(np.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))
