"""Rotation fitting: MotionReFit keypoints -> local joint rotations on a given rest skeleton.

This is the inverse of :func:`motionrefit_addon.core.fk.keypoints`. The network produces 28
keypoints (metres, Y-up, model space); an armature needs local rotations. The fit is analytic
and vectorised over frames, joint by joint in parent-chain order:

* **Joints with several keypoint children** (pelvis: hips + spine1; spine3: neck + collars;
  head: eyes; wrists: index1 + ring1 knuckles) get the rotation that best maps their rest child
  directions onto the target directions: a two-vector frame, refined by ``iterations`` Newton
  steps of the orthogonal polar decomposition (the least-squares/Wahba rotation over all child
  directions). This fixes the twist of the pelvis, chest, head and hands.
* **Joints with one keypoint child** get the minimal swing that points their bone at the
  child, plus a twist about the bone chosen in closed form (``atan2`` of the summed moments) from
  *hints*: the knee's bend axis (or the ankle's, for a straight knee) for the thigh, halfway
  between knee hinge and ankle hinge for the shin, the elbow's bend plane (or the palm, for a
  straight elbow: the knuckles decide) for the upper arm, half the hand's roll for the forearm,
  pelvis/chest twist interpolated along the spine, chest/head for the neck. A hint's weight
  grows with how well it is defined (e.g. the sine of the knee bend), and a prior keeping a
  hinge axis parallel to the parent's (or as in the ``reference`` clip) fades in only where all
  hints are weak, so degenerate
  cases (straight elbow or knee, pointed toes, zero-length vectors) stay defined and
  continuous, never NaN and without 180-degree twist flips.
* The root position is the pelvis keypoint. Bone lengths are the target skeleton's by
  construction (FK of the result on ``skeleton``); only directions come from the keypoints.
* Joints the keypoints do not determine -- feet (toe tips), jaw, eyeballs, fingers -- copy the
  ``reference`` clip's local rotations, or stay identity.

Accuracy (see ``tests/core/test_fit.py``): keypoints from FK of the same skeleton are
reproduced to numerical precision; keypoints of another skeleton with the same rest directions
but other bone lengths give bone directions within a fraction of a degree.

Run ``python -m motionrefit_addon.core.fit --bench`` for the frames/second figure.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from . import quaternion as Q
from .clip import Clip
from .skeleton import KEYPOINT_JOINTS, KEYPOINT_PARENTS, NUM_JOINTS, NUM_KEYPOINTS, Skeleton

__all__ = ["fit_rotations", "bone_direction_errors", "bench"]

_EPS = 1e-9
#: keypoint slot (0..27) of each SMPL-X joint that is a keypoint
_SLOT = {j: k for k, j in enumerate(KEYPOINT_JOINTS)}
_EX, _EY, _EZ = np.eye(3)

# Twist-hint weights (relative): the bend plane dominates once a knee/elbow bends a few degrees.
_W_PRIOR = 0.2     # towards zero twist relative to the parent ...
_PRIOR_FADE = 0.3  # ... used only while the hints' combined strength is below this
_W_FOOT_ON_HIP = 0.25
_W_HAND_ON_SHOULDER = 0.2


# ----------------------------------------------------------------------------- vector helpers


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (faster than ``np.cross`` for small batches)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


_SOFT_POWER = 2.0


def _soft(v: np.ndarray) -> np.ndarray:
    """Scale hint vectors by ``|v| ** (_SOFT_POWER - 1)``: a hint whose direction is ill-defined
    (short cross product, e.g. a nearly straight knee) loses weight faster than linearly."""
    return v * np.linalg.norm(v, axis=-1, keepdims=True) ** (_SOFT_POWER - 1.0)


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Normalise ``(F, 3)`` vectors; rows shorter than 1e-9 become ``fallback`` (broadcast, unit)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    fb = np.broadcast_to(fallback, v.shape)
    return np.where(n > _EPS, v / np.maximum(n, _EPS), fb)


def _any_perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit ``a (..., 3)`` (deterministic)."""
    helper = np.where(np.abs(a[..., :1]) < 0.9, _EX, _EY)
    p = _cross(a, helper)
    return p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), _EPS)


def _frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Orthonormal frames ``(..., 3, 3)`` (columns) from primary ``a`` and secondary ``b`` (unit a)."""
    e1 = a
    b_perp = b - np.sum(b * e1, axis=-1, keepdims=True) * e1
    e2 = _unit(b_perp, _any_perpendicular(e1))
    e3 = _cross(e1, e2)
    return np.stack([e1, e2, e3], axis=-1)


def _quat_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Minimal rotation quaternions taking unit ``u`` to unit ``v`` (both ``(F, 3)`` or broadcast)."""
    u, v = np.broadcast_arrays(u, v)
    w = 1.0 + np.sum(u * v, axis=-1, keepdims=True)
    xyz = _cross(u, v)
    opposite = w[..., 0] < 1e-9
    if np.any(opposite):
        xyz = np.where(opposite[..., None], _any_perpendicular(u), xyz)
        w = np.where(opposite[..., None], 0.0, w)
    return Q.normalize(np.concatenate([w, xyz], axis=-1))


def _polar_rotation(b: np.ndarray, fallback: np.ndarray, iterations: int) -> np.ndarray:
    """Orthogonal polar factor of ``b (F, 3, 3)`` by scaled Newton iteration (the rotation R that
    maximises ``trace(R^T b)``). Frames where ``b`` is near-singular or reflecting keep ``fallback``."""
    if iterations <= 0:
        return fallback
    def cof_det(x):  # cofactor matrix (= det * inverse-transpose) and determinant
        c0, c1, c2 = x[..., 0], x[..., 1], x[..., 2]
        k0 = _cross(c1, c2)
        return np.stack([k0, _cross(c2, c0), _cross(c0, c1)], axis=-1), np.sum(c0 * k0, axis=-1)

    det = cof_det(b)[1]
    scale = np.einsum("fij,fij->f", b, b)
    ok = det > 1e-6 * np.maximum(scale, _EPS) ** 1.5
    x = np.where(ok[:, None, None], b, fallback)
    for _ in range(iterations):
        cof, d = cof_det(x)
        d = np.where(np.abs(d) > _EPS, d, _EPS)
        g = np.abs(d) ** (-1.0 / 3.0)
        x = 0.5 * (g[:, None, None] * x + cof / (g * d)[:, None, None])
    good = ok & np.all(np.isfinite(x), axis=(1, 2))
    return np.where(good[:, None, None], x, fallback)


# ----------------------------------------------------------------------------- the fit


class _Fitter:
    def __init__(self, kp: np.ndarray, skeleton: Skeleton, iterations: int,
                 reference_local: np.ndarray | None = None, hold: np.ndarray | None = None) -> None:
        self.kp = kp
        self.reference_local = reference_local  # (F, 55, 3, 3) or None
        self.hold = hold                        # (55,) bool: joints that keep the reference's local rotation
        self.off = skeleton.offsets
        self.iterations = iterations
        self.F = kp.shape[0]
        self.glob: dict[int, np.ndarray] = {}
        self.local: dict[int, np.ndarray] = {}

    def p(self, joint: int) -> np.ndarray:
        return self.kp[:, _SLOT[joint]]

    def target_frame(self, joint: int, children: tuple[int, ...], primary, secondary) -> np.ndarray:
        """World rotation of a multi-child joint. ``primary``/``secondary`` are functions giving the
        frame-defining vectors from a ``{child: vector}`` dict (rest offsets or keypoint vectors)."""
        # Unit child directions: a skeleton with other bone lengths but the same rest directions
        # then gives exactly the same frames.
        rest = {c: self.off[c] / max(np.linalg.norm(self.off[c]), _EPS) for c in children}
        tgt = {c: _unit(self.p(c) - self.p(joint), rest[c]) for c in children}
        ra, rb = primary(rest), secondary(rest)
        ra = ra / np.linalg.norm(ra)
        rest_frame = _frame(ra, rb)
        ta = _unit(primary(tgt), rest_frame[:, 0])
        tb = secondary(tgt)
        tgt_frame = _frame(ta, tb)
        r0 = tgt_frame @ rest_frame.T
        # Least-squares refinement over all child directions (+ the frames' normal, so that
        # coplanar children still define a full-rank problem).
        b = np.einsum("fi,j->fij", tgt_frame[:, :, 2], rest_frame[:, 2])
        for c in children:
            b = b + np.einsum("fi,j->fij", tgt[c], rest[c])
        return _polar_rotation(b, r0, self.iterations)

    def _held(self, joint: int, parent: int | None) -> bool:
        """Give a held joint the reference's local rotation (its children are then solved below it)."""
        if self.hold is None or not self.hold[joint]:
            return False
        self.local[joint] = self.reference_local[:, joint]
        self.glob[joint] = self.local[joint] if parent is None else self.glob[parent] @ self.local[joint]
        return True

    def set_global(self, joint: int, parent: int | None, world: np.ndarray) -> None:
        if self._held(joint, parent):
            return
        self.glob[joint] = world
        self.local[joint] = world if parent is None else np.swapaxes(self.glob[parent], 1, 2) @ world

    def swing_twist(self, joint: int, parent: int, child: int, hints, prior_axis=None) -> None:
        """Solve a one-child joint. ``hints``: list of ``(rest_vector (3,), target_world (F,3), weight)``
        -- the joint's twist makes the rest vector (in the joint's rest frame) point as close as
        possible to the target direction, in the plane perpendicular to the bone. ``prior_axis``:
        the rest axis kept parallel to the parent's same axis by the weak zero-twist prior (or,
        with a reference clip, where the reference's local rotation puts it); a hinge axis
        (perpendicular to the bone, unchanged by the joint's main bend) keeps the prior
        meaningful at large bends."""
        if self._held(joint, parent):
            return
        gp = self.glob[parent]
        gpt = np.swapaxes(gp, 1, 2)
        d = self.off[child] / max(np.linalg.norm(self.off[child]), _EPS)
        t_world = self.p(child) - self.p(joint)
        rest_world = gp @ d
        a = _unit(np.einsum("fij,fj->fi", gpt, t_world), np.einsum("fij,fj->fi", gpt, rest_world))
        q_swing = _quat_between(d, a)
        def moments(s_rest, t_local):
            s = Q.rotate(q_swing, np.broadcast_to(s_rest, (self.F, 3)))
            s_perp = s - np.sum(s * a, -1, keepdims=True) * a
            t_perp = t_local - np.sum(t_local * a, -1, keepdims=True) * a
            return np.sum(a * _cross(s_perp, t_perp), -1), np.sum(s_perp * t_perp, -1)

        num = np.zeros(self.F)
        den = np.zeros(self.F)
        for s_rest, t_hint, w in hints:
            n, c = moments(s_rest, np.einsum("fij,fj->fi", gpt, t_hint))
            num += w * n
            den += w * c
        # The zero-twist prior fades in only where the hints are weak (degenerate), so it never
        # biases a well-determined twist and keeps degenerate frames defined and continuous.
        strength = np.hypot(num, den)
        w_prior = _W_PRIOR * np.clip(1.0 - strength / _PRIOR_FADE, 0.0, 1.0) ** 2
        prior = _any_perpendicular(d) if prior_axis is None else np.asarray(prior_axis, dtype=np.float64)
        if self.reference_local is None:
            prior_target = np.broadcast_to(prior, (self.F, 3))
        else:
            prior_target = np.einsum("fij,j->fi", self.reference_local[:, joint], prior)
        n, c = moments(prior, prior_target)
        num += w_prior * n
        den += w_prior * c
        theta = np.where(np.abs(num) + np.abs(den) > 1e-12, np.arctan2(num, den), 0.0)
        q = Q.multiply(Q.from_axis_angle(a * theta[:, None]), q_swing)
        m = Q.to_matrix(q)
        self.local[joint] = m
        self.glob[joint] = gp @ m

    def unit_dir(self, a: int, b: int, fallback: np.ndarray) -> np.ndarray:
        return _unit(self.p(b) - self.p(a), fallback)

    def run(self) -> None:
        off = self.off
        # Pelvis: hip axis + spine.
        hips = (1, 2, 3)
        self.set_global(0, None, self.target_frame(
            0, hips, lambda v: v[1] - v[2], lambda v: v[3] - 0.5 * (v[1] + v[2])))
        g0 = self.glob[0]
        # Chest (spine3) and head frames in world, from collars+neck and the eyes.
        chest = self.target_frame(9, (12, 13, 14), lambda v: v[12], lambda v: v[13] - v[14])
        head = self.target_frame(15, (23, 24), lambda v: 0.5 * (v[23] + v[24]), lambda v: v[23] - v[24])
        # Legs.
        for hip, knee, ankle, foot in ((1, 4, 7, 10), (2, 5, 8, 11)):
            foot_rest = off[foot] / np.linalg.norm(off[foot])
            shin = self.unit_dir(knee, ankle, g0 @ (-_EY))
            foot_dir = self.unit_dir(ankle, foot, g0 @ foot_rest)
            thigh = self.unit_dir(hip, knee, g0 @ (-_EY))
            # The knee and ankle hinge about the leg's +X: the thigh's X follows the knee's bend
            # axis (thigh x shin), or the ankle's (foot x shin) when the knee is straight.
            self.swing_twist(hip, 0, knee, [(_EX, _cross(thigh, shin), 1.0),
                                            (_EX, _cross(foot_dir, shin), _W_FOOT_ON_HIP)], prior_axis=_EX)
            # Shin roll: half-way between a pure knee hinge (thigh's X) and the ankle hinge
            # (foot x shin). The foot hint fades out smoothly when the toes point along the
            # shin (kicks, pointe), so the knee never flips.
            self.swing_twist(knee, hip, ankle, [(_EX, self.glob[hip][:, :, 0], 1.0),
                                                (_EX, _soft(_cross(foot_dir, shin)), 1.0)], prior_axis=_EX)
            self.swing_twist(ankle, knee, foot, [], prior_axis=_EX)
        # Spine: twist shared between pelvis and chest.
        self.swing_twist(3, 0, 6, [(_EX, _unit(2 * g0[:, :, 0] + chest[:, :, 0], _EX), 1.0)], prior_axis=_EX)
        self.swing_twist(6, 3, 9, [(_EX, _unit(g0[:, :, 0] + 2 * chest[:, :, 0], _EX), 1.0)], prior_axis=_EX)
        self.set_global(9, 6, chest)
        chest = self.glob[9]
        self.swing_twist(12, 9, 15, [(_EX, _unit(chest[:, :, 0] + head[:, :, 0], _EX), 1.0)], prior_axis=_EX)
        self.set_global(15, 12, head)
        # Arms.
        for collar, shoulder, elbow, wrist, index1, ring1 in ((13, 16, 18, 20, 25, 34),
                                                              (14, 17, 19, 21, 40, 49)):
            hand = self.target_frame(wrist, (index1, ring1), lambda v, i=index1, r=ring1: 0.5 * (v[i] + v[r]),
                                     lambda v, i=index1, r=ring1: v[i] - v[r])
            thumb_side = hand[:, :, 2]  # the hand's +Z: the index/thumb side (forward in the T-pose)
            forearm = self.unit_dir(elbow, wrist, chest @ (off[wrist] / np.linalg.norm(off[wrist])))
            self.swing_twist(collar, 9, shoulder, [], prior_axis=_EZ)
            # The elbow bends the forearm towards the upper arm's +Z (T-pose forward); with a
            # straight elbow the palm normal (hand Y, parallel to the elbow hinge) decides.
            self.swing_twist(shoulder, collar, elbow, [(_EZ, forearm, 1.0),
                                                       (_EY, hand[:, :, 1], _W_HAND_ON_SHOULDER)], prior_axis=_EZ)
            # Forearm roll: half of the hand's twist goes into the elbow (the other half stays
            # in the wrist): the hand's thumb side (unchanged by wrist flexion) and the upper
            # arm's Y (the elbow hinge in the T-pose, unchanged by elbow flexion) get equal say.
            self.swing_twist(elbow, shoulder, wrist, [(_EZ, thumb_side, 0.5),
                                                      (_EY, self.glob[shoulder][:, :, 1], 0.5)], prior_axis=_EY)
            self.set_global(wrist, elbow, hand)


def fit_rotations(keypoints: np.ndarray, skeleton: Skeleton, *, reference: Clip | None = None,
                  iterations: int = 8, fps: float | None = None, start_frame: int = 0,
                  hold_joints: np.ndarray | None = None) -> Clip:
    """Fit local rotations on ``skeleton`` to ``keypoints``.

    * ``keypoints``: ``(F, 28, 3)`` MotionReFit keypoints, metres, model space (Y-up).
    * ``skeleton``: the target rest skeleton; the result's bone lengths are exactly its own.
    * ``reference``: optional clip with ``F`` frames whose local rotations are copied for the
      joints the keypoints do not determine (feet, jaw, eyeballs, fingers; identity otherwise),
      and whose twists replace "zero twist" as the fallback where the keypoints leave a twist
      undetermined (collars, ankles, straight limbs).
    * ``iterations``: Newton steps of the least-squares refinement of the multi-child joints
      (0 keeps the plain two-vector frames).
    * ``fps``: the returned clip's frame rate (default ``reference.fps``, else 1.0 placeholder).
    * ``hold_joints``: ``(55,)`` bool, joints that keep ``reference``'s local rotations exactly (the body-part
      lock, :mod:`core.affect`); the other joints are fitted below them. A held pelvis (joint 0) also keeps
      the reference's root positions, so every joint whose chain up to the pelvis is held equals the
      reference's in world space.

    Returns a :class:`Clip` with ``rotations (F, 55, 4)`` (sign-continuous over time) and
    ``root_positions`` = the pelvis keypoints.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must have shape (frames, 28, 3), got {kp.shape}")
    if kp.shape[0] == 0:
        raise ValueError("keypoints have no frames")
    if not np.all(np.isfinite(kp)):
        bad = np.argwhere(~np.isfinite(kp).all(axis=(1, 2)))[:, 0]
        raise ValueError(f"keypoints contain NaN/inf (frames {bad[:5].tolist()}...); fix the source")
    F = kp.shape[0]
    if reference is not None and reference.num_frames != F:
        raise ValueError(f"reference clip has {reference.num_frames} frames but keypoints have {F}; "
                         "resample the reference to the keypoints' frames first")
    hold = None
    if hold_joints is not None:
        hold = np.asarray(hold_joints, dtype=bool)
        if hold.shape != (NUM_JOINTS,):
            raise ValueError(f"hold_joints must be a ({NUM_JOINTS},) bool mask, got shape {hold.shape}")
        if reference is None and hold.any():
            raise ValueError("hold_joints needs the reference clip whose rotations the held joints keep")
        hold = hold if hold.any() else None
    ref_local = None if reference is None else Q.to_matrix(reference.rotations)
    fitter = _Fitter(kp, skeleton, int(iterations), ref_local, hold)
    fitter.run()
    rot = (np.array(reference.rotations) if reference is not None else Q.identity((F, NUM_JOINTS)))
    joints = [j for j in sorted(fitter.local) if hold is None or not hold[j]]
    mats = np.stack([fitter.local[j] for j in joints], axis=1)  # (F, n, 3, 3)
    rot[:, joints] = Q.from_matrix(mats)                        # held joints: the reference's own quaternions
    rot = Q.make_continuous(rot, axis=0)
    root = kp[:, 0].copy() if hold is None or not hold[0] else np.array(reference.root_positions, np.float64)
    if fps is None:
        fps = reference.fps if reference is not None else 1.0
    meta = dict(reference.meta) if reference is not None else {}
    return Clip(fps, skeleton, rot, root, start_frame=start_frame, meta=meta)


def bone_direction_errors(kp_a: np.ndarray, kp_b: np.ndarray) -> np.ndarray:
    """``(F, 27)`` angles in degrees between corresponding keypoint bones (each keypoint minus its
    parent in ``KEYPOINT_PARENTS``) of two ``(F, 28, 3)`` keypoint sequences."""
    child = np.arange(1, NUM_KEYPOINTS)
    parent = np.array(KEYPOINT_PARENTS[1:])
    va = kp_a[:, child] - kp_a[:, parent]
    vb = kp_b[:, child] - kp_b[:, parent]
    cos = np.sum(va * vb, -1) / np.maximum(np.linalg.norm(va, axis=-1) * np.linalg.norm(vb, axis=-1), _EPS)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def bench(frames: int = 3000, repeats: int = 3, seed: int = 0) -> float:
    """Frames per second of :func:`fit_rotations` on a synthetic random-motion clip (one process)."""
    from .fk import keypoints
    from .skeleton import neutral_skeleton

    rng = np.random.default_rng(seed)
    sk = neutral_skeleton()
    t = np.linspace(0, 20, frames)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, (1, NUM_JOINTS, 3))
    amp = rng.uniform(0.1, 0.6, (1, NUM_JOINTS, 3))
    rot = Q.from_axis_angle(amp * np.sin(t * rng.uniform(0.5, 3, (1, NUM_JOINTS, 3)) + phase))
    clip = Clip(30.0, sk, rot, np.tile(sk.offsets[0], (frames, 1)))
    kp = keypoints(clip)
    fit_rotations(kp[:50], sk)  # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit_rotations(kp, sk)
        best = min(best, time.perf_counter() - t0)
    return frames / best


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m motionrefit_addon.core.fit",
                                 description="Rotation fitting (keypoints -> rotations).")
    ap.add_argument("--bench", action="store_true", help="print fit speed in frames/s")
    ap.add_argument("--frames", type=int, default=3000)
    args = ap.parse_args(argv)
    if not args.bench:
        ap.print_help()
        return 0
    fps = bench(args.frames)
    print(f"fit_rotations: {fps:,.0f} frames/s ({args.frames} frames, best of 3, one process)")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
