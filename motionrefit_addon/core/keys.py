"""Keys an animator can work with (bpy-free): key reduction with an error bound, Bézier handles and
Bézier segment splitting, plus Blender's rotation-mode conversions they measure errors with.

An edit comes out of the engine as a value on every frame. :func:`reduce_keys` keeps as few of those
frames as keys as it can, so that the Bézier curve through them stays within a stated tolerance of
every frame's value: rotations measured as the angle (degrees) of the rotation the bone's channels
give (quaternion, axis-angle or any Euler order, evaluated like Blender does), locations as the
distance (cm). It works on a whole batch of bones at once (``(B, F, C)`` arrays).

The curve model is Blender's own Bézier F-curve with each key's handles one third of the way to its
neighbours, on the tangent the edit has there (:func:`bezier_handles`): the frame then runs linearly
along each segment, so Blender's Bézier evaluation is exactly the cubic Hermite spline
:func:`hermite` computes (checked against ``FCurve.evaluate`` to float32 precision in
``tests/blender/test_edit_keys.py``). Handles are written as ``ALIGNED``: smooth, and an animator can
drag them.

The reduction is a Douglas-Peucker split, vectorised: start with the first and last frame (plus any
frames the caller pins), evaluate every segment's curve at every frame, add the frame of the largest
error in each segment that exceeds the tolerance (on the channel furthest off there: each F-curve keeps
its own keys), fit the key tangents to all frames by least squares, repeat; then drop the keys the
splitting added that are no longer needed. The bound holds at the frames given (whole frames for an
edit), measured on the bone (its rotation angle), not per channel.

``split_bezier`` cuts one Bézier segment at a frame without changing its shape (de Casteljau, after
Blender's own handle correction), which is how the writer joins an edited range to the source's keys.

Measured on the demo edit (``tools/bench_keys.py``; ``docs/keys.md``): at the same 0.5 degree / 0.5 cm
bound it keeps about a third fewer keys than Blender's ``graph.decimate`` (2,715 against 4,238 on the
whole action, 986 against 1,502 on frames 40-90), in about the same time.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import quaternion as Q
from .settings import DEFAULT_KEY_TOLERANCE_CM as DEFAULT_TOLERANCE_CM  # noqa: F401  (re-exported)
from .settings import DEFAULT_KEY_TOLERANCE_DEG as DEFAULT_TOLERANCE_DEG  # noqa: F401

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
ROTATION_MODES = ("QUATERNION", "AXIS_ANGLE") + EULER_ORDERS


# --------------------------------------------------------------------------------------
# Blender rotation modes -> quaternions (numpy; the Blender layer and the reducer share these)
# --------------------------------------------------------------------------------------
def euler_to_quaternion(euler: np.ndarray, order: str) -> np.ndarray:
    """Blender Euler angles ``(..., 3)`` (radians, X/Y/Z angles) in rotation mode ``order`` -> ``(..., 4)`` wxyz.

    Blender's mode ``"XYZ"`` rotates about X first, then Y, then Z: ``R = Rz Ry Rx``, i.e. the core's
    :func:`~motionrefit_addon.core.quaternion.from_euler` with the axes reversed."""
    euler = np.asarray(euler, dtype=np.float64)
    outer_first = order[::-1]
    return Q.from_euler(euler[..., ["XYZ".index(a) for a in outer_first]], outer_first)


def axis_angle_to_quaternion(axis_angle: np.ndarray) -> np.ndarray:
    """Blender ``rotation_axis_angle`` values ``(..., 4)`` = (angle, x, y, z) -> ``(..., 4)`` wxyz.

    The axis need not be unit length; a zero axis means no rotation (as in Blender)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    axis = v[..., 1:]
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.where(n > 1e-12, axis / np.maximum(n, 1e-12), 0.0)
    q = Q.from_axis_angle(unit * v[..., :1])
    q[n[..., 0] <= 1e-12] = (1.0, 0.0, 0.0, 0.0)
    return q


def normalized_quaternions(q: np.ndarray) -> np.ndarray:
    """Blender's reading of quaternion channels: normalised, a zero quaternion as the identity."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = q / np.maximum(n, 1e-30)
    out[n[..., 0] <= 1e-12] = (1.0, 0.0, 0.0, 0.0)
    return out


def mode_quaternions(values: np.ndarray, mode: str) -> np.ndarray:
    """The rotation Blender poses from channel ``values (..., C)`` of rotation ``mode``, as ``(..., 4)`` wxyz."""
    if mode == "QUATERNION":
        return normalized_quaternions(values)
    if mode == "AXIS_ANGLE":
        return axis_angle_to_quaternion(values)
    if mode in EULER_ORDERS:
        return euler_to_quaternion(values, mode)
    raise ValueError(f"unknown rotation mode {mode!r}; use one of {', '.join(ROTATION_MODES)}")


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between unit quaternions ``a`` and ``b`` ``(..., 4)``, accurate near zero
    (``4 asin(|a -+ b| / 2)``, not ``acos`` of the dot product)."""
    d = np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return np.degrees(4.0 * np.arcsin(np.clip(0.5 * d, 0.0, 1.0)))


def channel_error(kind: str, cm_per_unit: float = 100.0) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``error(approx (..., C), exact (..., C)) -> (...)`` for channels of ``kind``: a rotation mode
    (:data:`ROTATION_MODES`; degrees), ``"location"`` (cm; ``cm_per_unit`` converts the channel's units) or
    ``"scalar"`` (plain numbers: the largest difference)."""
    if kind == "location":
        return lambda approx, exact: np.linalg.norm(approx - exact, axis=-1) * cm_per_unit
    if kind == "scalar":
        return lambda approx, exact: np.abs(approx - exact).max(axis=-1)
    if kind not in ROTATION_MODES:
        raise ValueError(f"unknown channel kind {kind!r}; use 'location', 'scalar' or one of "
                         f"{', '.join(ROTATION_MODES)}")
    return lambda approx, exact: rotation_error_deg(mode_quaternions(approx, kind), mode_quaternions(exact, kind))


# --------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------
def hermite(frames: np.ndarray, key_frames: np.ndarray, key_values: np.ndarray, key_slopes: np.ndarray) -> np.ndarray:
    """The cubic Hermite spline through keys ``(K,)`` / ``(K, C)`` / ``(K, C)`` (value per frame) at ``frames``
    ``(F,)`` -> ``(F, C)``: Blender's Bézier curve with :func:`bezier_handles`. Constant outside the keys."""
    frames = np.asarray(frames, dtype=np.float64)
    kf = np.asarray(key_frames, dtype=np.float64)
    seg = np.clip(np.searchsorted(kf, frames, side="right") - 1, 0, max(len(kf) - 2, 0))
    if len(kf) == 1:
        return np.repeat(np.asarray(key_values, dtype=np.float64)[:1], len(frames), axis=0)
    x0, x1 = kf[seg], kf[seg + 1]
    h = (x1 - x0)[:, None]
    t = np.clip((frames - x0) / (x1 - x0), 0.0, 1.0)[:, None]
    return _hermite_basis(t, h, key_values[seg], key_slopes[seg], key_values[seg + 1], key_slopes[seg + 1])


def _hermite_basis(t, h, v0, m0, v1, m1):
    t2 = t * t
    t3 = t2 * t
    return ((2 * t3 - 3 * t2 + 1) * v0 + (t3 - 2 * t2 + t) * h * m0
            + (-2 * t3 + 3 * t2) * v1 + (t3 - t2) * h * m1)


def bezier_handles(key_frames: np.ndarray, key_values: np.ndarray, key_slopes: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Blender handles ``(left, right)``, each ``(K, C, 2)`` (frame, value), that make the Bézier curve
    through the keys the :func:`hermite` spline: one third of the way to each neighbour along the slope
    (the first key's left and the last key's right handle mirror their other handle)."""
    kf = np.asarray(key_frames, dtype=np.float64)
    gaps = np.diff(kf)
    if len(gaps) == 0:
        gaps = np.ones(1)
    before = np.concatenate([gaps[:1], gaps]) / 3.0
    after = np.concatenate([gaps, gaps[-1:]]) / 3.0
    slopes = np.asarray(key_slopes, dtype=np.float64)
    values = np.asarray(key_values, dtype=np.float64)
    left = np.stack(np.broadcast_arrays((kf - before)[:, None], values - slopes * before[:, None]), axis=-1)
    right = np.stack(np.broadcast_arrays((kf + after)[:, None], values + slopes * after[:, None]), axis=-1)
    return left, right


def _bezier_point(p0, p1, p2, p3, t):
    s = 1.0 - t
    return s ** 3 * p0 + 3 * s * s * t * p1 + 3 * s * t * t * p2 + t ** 3 * p3


def correct_bezier_segment(p0, p1, p2, p3):
    """Blender's handle correction of a Bézier F-curve segment (``BKE_fcurve_correct_bezpart``): handles
    whose frame lengths add up to more than the segment are shortened in proportion, so the frame never
    runs backwards. Points are ``(2,)`` (frame, value); returns the corrected ``(p1, p2)``."""
    p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
    h1, h2 = p0 - p1, p3 - p2
    len1, len2, length = abs(h1[0]), abs(h2[0]), p3[0] - p0[0]
    if len1 + len2 == 0.0 or len1 + len2 <= length:
        return p1, p2
    fac = length / (len1 + len2)
    return p0 - fac * h1, p3 - fac * h2


def split_bezier(p0, p1, p2, p3, frame: float):
    """Cut the Bézier F-curve segment ``p0`` (key), ``p1`` (its right handle), ``p2`` (the next key's left
    handle), ``p3`` (next key) at ``frame`` without changing its shape. Returns ``(p1', left, mid, right,
    p2')``: the first key's new right handle, the new key's left handle, the new key, its right handle
    and the next key's new left handle (all ``(2,)``; the handles keep their directions)."""
    p0, p3 = np.asarray(p0, dtype=np.float64), np.asarray(p3, dtype=np.float64)
    p1, p2 = correct_bezier_segment(p0, p1, p2, p3)
    lo, hi = 0.0, 1.0
    for _ in range(60):  # the corrected curve's frame rises monotonically with t
        t = 0.5 * (lo + hi)
        if _bezier_point(p0[0], p1[0], p2[0], p3[0], t) < frame:
            lo = t
        else:
            hi = t
    t = 0.5 * (lo + hi)
    a, b, c = p0 + t * (p1 - p0), p1 + t * (p2 - p1), p2 + t * (p3 - p2)
    d, e = a + t * (b - a), b + t * (c - b)
    mid = d + t * (e - d)
    mid[0] = frame
    return a, d, mid, e, c


# --------------------------------------------------------------------------------------
# Key reduction
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)  # holds arrays
class ReducedKeys:
    """The keys :func:`reduce_keys` kept for a batch of ``B`` groups of ``C`` curves (a bone's channels) over
    ``F`` frames.

    ``keep (B, F, C)``: the frames each curve keeps as keys; ``slopes (B, F, C)``: each curve's tangent (value
    per frame) at its keys; ``max_error (B,)``: the largest error of the reduced group against the values over
    all frames (degrees or cm); ``error (B, F)``: the error at each frame."""

    keep: np.ndarray
    slopes: np.ndarray
    max_error: np.ndarray
    error: np.ndarray

    @property
    def key_count(self) -> np.ndarray:
        """Keys per group ``(B,)``, all its curves together."""
        return self.keep.sum(axis=(1, 2))


def data_slopes(frames: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The tangent of sampled ``values (B, F, C)`` at each of ``frames (F,)``: central differences inside,
    one-sided at the ends (``numpy.gradient``, second order on uneven spacing)."""
    if values.shape[1] < 2:
        return np.zeros_like(values)
    return np.gradient(values, np.asarray(frames, dtype=np.float64), axis=1)


def evaluate_keys(frames: np.ndarray, values: np.ndarray, slopes: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The curves through the kept frames of ``values (B, F, C)`` with ``slopes``, at every frame: ``(B, F, C)``.
    ``keep (B, F)`` must hold each curve's first and last frame."""
    B, F = keep.shape
    idx = np.arange(F)
    left = np.maximum.accumulate(np.where(keep, idx, 0), axis=1)
    right = np.minimum.accumulate(np.where(keep, idx, F - 1)[:, ::-1], axis=1)[:, ::-1]
    frames = np.asarray(frames, dtype=np.float64)
    x0, x1 = frames[left], frames[right]
    h = x1 - x0
    t = np.where(h > 0, (frames[None] - x0) / np.where(h > 0, h, 1.0), 0.0)[..., None]

    def at(a, i):
        return np.take_along_axis(a, i[..., None], axis=1)

    return _hermite_basis(t, h[..., None], at(values, left), at(slopes, left), at(values, right), at(slopes, right))


def _tridiagonal_solve(sub, diag, sup, rhs):
    """Solve tridiagonal systems ``(B, K)`` bands, ``rhs (B, K, C)`` (Thomas algorithm; the systems here are
    symmetric positive definite, so no pivoting is needed)."""
    B, K = diag.shape
    d = diag.copy()
    r = rhs.copy()
    for i in range(1, K):
        w = sub[:, i] / d[:, i - 1]
        d[:, i] -= w * sup[:, i - 1]
        r[:, i] -= w[:, None] * r[:, i - 1]
    x = np.empty_like(r)
    x[:, -1] = r[:, -1] / d[:, -1, None]
    for i in range(K - 2, -1, -1):
        x[:, i] = (r[:, i] - sup[:, i, None] * x[:, i + 1]) / d[:, i, None]
    return x


def fit_slopes(frames: np.ndarray, values: np.ndarray, keep: np.ndarray, prior: np.ndarray,
               fixed: np.ndarray | None = None, prior_weight: float = 1e-3) -> np.ndarray:
    """Key tangents that fit the curve through the kept frames of ``values (B, F, C)`` to all frames in the
    least-squares sense (the key values stay the data's). The spline is linear in its tangents, so this is one
    tridiagonal system per curve; ``prior (B, F, C)`` (the data's tangents) weighted ``prior_weight`` keeps it
    well posed where a segment has no frames inside, and ``fixed (B, F)`` frames keep their ``prior`` tangent
    exactly. Returns ``(B, F, C)`` tangents (the prior's at frames that are not keys)."""
    frames = np.asarray(frames, dtype=np.float64)
    B, F, C = values.shape
    count = keep.sum(axis=1)
    Kmax = int(count.max())
    order = np.cumsum(keep, axis=1) - 1                  # the key ordinal of each key / of the segment's left key
    rows = np.broadcast_to(np.arange(B)[:, None], (B, F))
    key_frames = np.zeros((B, Kmax), dtype=np.int64)
    key_frames[rows[keep], order[keep]] = np.broadcast_to(np.arange(F), (B, F))[keep]
    diag = np.zeros((B, Kmax))
    off = np.zeros((B, Kmax))                             # off[k] couples keys k and k+1
    rhs = np.zeros((B, Kmax, C))
    inside = ~keep
    b, f = np.nonzero(inside)
    s = order[b, f]
    f0, f1 = key_frames[b, s], key_frames[b, np.minimum(s + 1, Kmax - 1)]
    h = frames[f1] - frames[f0]
    t = (frames[f] - frames[f0]) / h
    u = h * (t ** 3 - 2 * t ** 2 + t)
    v = h * (t ** 3 - t ** 2)
    y0, y1 = values[b, f0], values[b, f1]
    r = values[b, f] - ((2 * t ** 3 - 3 * t ** 2 + 1)[:, None] * y0 + (-2 * t ** 3 + 3 * t ** 2)[:, None] * y1)
    at, nxt = b * Kmax + s, b * Kmax + s + 1
    size = B * Kmax

    def add(index, weights):
        return np.bincount(index, weights, minlength=size)

    diag += (add(at, u * u) + add(nxt, v * v)).reshape(B, Kmax)
    off += add(at, u * v).reshape(B, Kmax)
    for c in range(C):
        rhs[:, :, c] += (add(at, u * r[:, c]) + add(nxt, v * r[:, c])).reshape(B, Kmax)
    kb, kf = np.nonzero(keep)
    weight = np.full(len(kb), prior_weight)
    if fixed is not None:
        weight = np.where(fixed[kb, kf], 1e12, weight)
    diag[kb, order[kb, kf]] += weight
    rhs[kb, order[kb, kf]] += weight[:, None] * prior[kb, kf]
    pad = np.arange(Kmax)[None, :] >= count[:, None]
    diag[pad] = 1.0
    off[pad] = 0.0
    off[np.arange(B), count - 1] = 0.0
    sub = np.concatenate([np.zeros((B, 1)), off[:, :-1]], axis=1)
    slopes_k = _tridiagonal_solve(sub, diag, off, rhs)
    out = np.array(prior, dtype=np.float64, copy=True)
    out[kb, kf] = slopes_k[kb, order[kb, kf]]
    return out


def reduce_keys(frames: np.ndarray, values: np.ndarray, error: Callable[[np.ndarray, np.ndarray], np.ndarray],
                tolerance: float, *, slopes: np.ndarray | None = None, pinned: np.ndarray | None = None,
                fixed_slopes: np.ndarray | None = None, fit: bool = True, shared: bool = False) -> ReducedKeys:
    """Few keys (greedy) so that the Bézier curves through them stay within ``tolerance`` of ``values``.

    * ``frames (F,)``: increasing frame numbers; ``values (B, F, C)``: B groups of C curves (a bone's rotation
      or location channels) sampled there; ``error(approx, exact)`` ``(..., C) -> (...)``: the group's error,
      e.g. :func:`channel_error`; ``tolerance``: in its units (>= 0; 0 keeps every frame that differs).
    * ``slopes (B, F, C)``: the data's tangents (default :func:`data_slopes`); with ``fit`` (default) the key
      tangents are fitted to all frames (:func:`fit_slopes`), except at ``fixed_slopes (B, F)`` frames, which keep
      ``slopes``; without ``fit`` the keys take ``slopes`` as they are.
    * ``pinned (B, F)``: frames every curve of the group keeps as keys (the first and last always are);
      ``shared``: all curves of a group key the same frames (default: each curve its own, like Blender's
      decimate; a frame whose error is too large gets a key on the curve that is furthest off there).
    See the module docstring for the method."""
    frames = np.asarray(frames, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or values.shape[1] != len(frames):
        raise ValueError(f"values must be (B, F={len(frames)}, C), got {values.shape}")
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance}")
    if len(frames) > 1 and not np.all(np.diff(frames) > 0):
        raise ValueError("frames must increase")
    B, F, C = values.shape
    prior = data_slopes(frames, values) if slopes is None else np.asarray(slopes, dtype=np.float64)
    pins = np.zeros((B, F), dtype=bool) if pinned is None else np.array(pinned, dtype=bool)
    if F == 0:
        return ReducedKeys(np.zeros((B, 0, C), dtype=bool), prior, np.zeros(B), np.zeros((B, 0)))
    pins[:, 0] = pins[:, -1] = True

    def rows(a):                      # (B, F, C) -> one row per curve (B*C, F, 1)
        return np.ascontiguousarray(np.moveaxis(a, 2, 1)).reshape(B * C, F, 1)

    def groups(a):                    # (B*C, F, 1) -> (B, F, C)
        return np.moveaxis(a.reshape(B, C, F), 1, 2)

    vals_r, prior_r = rows(values), rows(prior)
    fixed_r = None if fixed_slopes is None else np.repeat(np.asarray(fixed_slopes, dtype=bool), C, axis=0)
    keep = np.repeat(pins, C, axis=0)  # (B*C, F)

    def curves(keep):
        slopes_r = fit_slopes(frames, vals_r, keep, prior_r, fixed_r) if fit else prior_r
        approx = groups(evaluate_keys(frames, vals_r, slopes_r, keep))
        return slopes_r, approx, error(approx, values)

    def blame(approx, err):           # (B*C, F): the group's error, on the curve(s) that cause it
        if shared or C == 1:
            return np.repeat(err, C, axis=0)
        owner = np.argmax(np.abs(approx - values), axis=2)                  # (B, F)
        mine = owner[:, None, :] == np.arange(C)[None, :, None]             # (B, C, F)
        return (np.where(mine, err[:, None, :], 0.0)).reshape(B * C, F)

    while True:
        _, approx, err = curves(keep)
        e = np.where(keep, 0.0, blame(approx, err))
        worst = _segment_max(e, keep)
        hit = (e == worst) & (e > tolerance)
        if not hit.any():
            break
        flat = hit.ravel()
        starts = np.flatnonzero(keep.ravel())
        segment = np.cumsum(keep.ravel()) - 1
        count = np.cumsum(flat)
        first = (flat & (count - (count - flat)[starts][segment] == 1)).reshape(keep.shape)
        if shared:
            first = np.repeat(first.reshape(B, C, F).any(axis=1), C, axis=0)
        keep = keep | first
    keep = _prune(curves, keep, np.repeat(pins, C, axis=0), tolerance, B, C, shared)
    slopes_r, _, final = curves(keep)
    return ReducedKeys(np.moveaxis(keep.reshape(B, C, F), 1, 2), groups(slopes_r), final.max(axis=1), final)


def _segment_max(err: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """``(R, F)``: the largest ``err`` of the segment (between kept frames) each frame of each row lies in;
    every row must start with a kept frame."""
    flat_keep = keep.ravel()
    starts = np.flatnonzero(flat_keep)
    segment = np.cumsum(flat_keep) - 1
    return np.maximum.reduceat(err.ravel(), starts)[segment].reshape(keep.shape)


def _prune(curves, keep, pins, tolerance, B, C, shared, rounds: int = 3):
    """Drop keys the splitting added that the curves no longer need: every other key of one curve of each group
    at once (so no two neighbours go together, and a group's other curves stay put), kept where the merged
    segment would exceed the tolerance. With fitted tangents the fit changes with the keys: a round whose
    result breaks the tolerance is undone."""
    curve_of = np.tile(np.arange(C), B)[:, None]        # (B*C, 1)
    quiet = 0
    passes = [(p, None) for p in (0, 1)] if (shared or C == 1) else [(p, c) for p in (0, 1) for c in range(C)]
    for r in range(rounds * len(passes)):
        parity, c = passes[r % len(passes)]
        ordinal = np.cumsum(keep, axis=1) - 1
        candidate = keep & ~pins & (ordinal % 2 == parity)
        if c is not None:
            candidate &= curve_of == c
        if candidate.any():
            trial = keep & ~candidate
            _, _, err = curves(trial)
            worst = _segment_max(np.repeat(err, C, axis=0), trial)
            drop = candidate & (worst <= tolerance)
            if drop.any():
                if shared:
                    drop = np.repeat(drop.reshape(B, C, -1).all(axis=1), C, axis=0)
                new = keep & ~drop
                ok = np.repeat(curves(new)[2].max(axis=1) <= tolerance, C)   # per group: the fits are separate
                if ok.any():
                    keep = np.where(ok[:, None], new, keep)
                    quiet = 0
                    continue
        quiet += 1
        if quiet >= len(passes):
            break
    return keep
