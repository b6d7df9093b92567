"""A procedural walk cycle on the project's neutral skeleton (written by code, no mocap).

Joint angles are smooth periodic functions of the gait phase; the root translation is then
solved so the stance foot stays planted on the floor (y = 0): horizontally the root moves by
minus the stance foot's motion relative to the root, vertically it keeps the lowest foot point
on the floor. The result faces +Z and walks towards +Z, model space (Y-up, metres).
"""
from __future__ import annotations

import numpy as np

from ..core import quaternion as Q
from ..core.clip import Clip
from ..core.fk import forward_kinematics_arrays
from ..core.skeleton import JOINT_INDEX as J, NUM_JOINTS, Skeleton, neutral_skeleton

_X, _Y, _Z = np.eye(3)


def _rot(axis: np.ndarray, degrees: np.ndarray) -> np.ndarray:
    """Quaternions ``(F, 4)`` about a fixed ``axis`` by per-frame ``degrees``."""
    return Q.from_axis_angle(np.radians(np.asarray(degrees))[:, None] * axis)


def walk_clip(seconds: float = 4.0, fps: float = 30.0, *, period: float = 1.1, skeleton: Skeleton | None = None,
              start_frame: int = 1, seed: int | None = 0) -> Clip:
    """A walk of ``seconds`` at ``fps`` (``round(seconds * fps) + 1`` frames).

    ``period``: seconds per gait cycle (two steps). ``seed``: adds a small, deterministic
    high-frequency sway (a few millimetres at 3-7 Hz, as real capture has) so a pipeline that
    drops detail is measurable; ``None`` for the pure cycle."""
    sk = skeleton or neutral_skeleton()
    n = int(round(seconds * fps)) + 1
    t = np.arange(n) / fps
    phi = 2.0 * np.pi * t / period
    rot = Q.identity((n, NUM_JOINTS))

    def put(name: str, q: np.ndarray) -> None:
        rot[:, J[name]] = Q.multiply(q, rot[:, J[name]])

    for side, ph, s in (("left", phi, 1.0), ("right", phi + np.pi, -1.0)):
        hip = 22.0 * np.sin(ph)                                     # + = leg forward
        knee = 6.0 + 45.0 * np.maximum(0.0, np.cos(ph + 0.35)) ** 1.5
        ankle = 8.0 * np.sin(ph - 0.6)
        put(f"{side}_hip", _rot(_X, -hip))
        put(f"{side}_knee", _rot(_X, knee))
        put(f"{side}_ankle", _rot(_X, -ankle))
        # arms: lowered from the T-pose, swinging against the same-side leg, elbows a little bent
        swing = -18.0 * np.sin(ph)
        lower = _rot(_Z, np.full(n, -s * 72.0))
        put(f"{side}_shoulder", Q.multiply(_rot(_X, -swing), lower))
        put(f"{side}_elbow", _rot(_Y, -s * (18.0 + 8.0 * np.maximum(0.0, np.sin(ph + np.pi)))))
        put(f"{side}_collar", _rot(_Z, np.full(n, -s * 4.0)))
    put("pelvis", _rot(_Y, 5.0 * np.sin(phi)))
    put("spine1", _rot(_Y, -2.5 * np.sin(phi)))
    put("spine3", _rot(_Y, -3.0 * np.sin(phi)))
    put("spine2", _rot(_X, np.full(n, 3.0)))                          # slight forward lean
    put("head", _rot(_X, np.full(n, -3.0)))
    if seed is not None:
        rng = np.random.default_rng(seed)
        for name in ("spine1", "spine3", "neck", "left_shoulder", "right_shoulder", "left_hip", "right_hip"):
            f = rng.uniform(3.0, 7.0, size=3)
            p = rng.uniform(0, 2 * np.pi, size=3)
            aa = 0.6 * np.sin(2 * np.pi * f[None] * t[:, None] + p[None])   # degrees
            put(name, Q.from_axis_angle(np.radians(aa)))

    # Plant the stance foot: solve the root translation.
    rel = np.tile(sk.offsets[0], (n, 1))
    pos, _ = forward_kinematics_arrays(sk, rot, rel, joints=12)
    rest = sk.rest_positions()
    feet = []
    for side in ("left", "right"):
        a, f = J[f"{side}_ankle"], J[f"{side}_foot"]
        # lowest point of the foot: heel (ankle minus its rest height) or toe ball
        heel = pos[:, a] - np.array([0.0, rest[a, 1], 0.0])
        toe = pos[:, f] - np.array([0.0, rest[f, 1], 0.0])
        low = np.where((heel[:, 1] < toe[:, 1])[:, None], heel, toe)
        feet.append(low)
    feet = np.stack(feet)                                              # (2, F, 3)
    stance = np.argmin(feet[:, :, 1], axis=0)                          # (F,)
    root = np.zeros((n, 3))
    for i in range(1, n):
        k = stance[i]
        step = feet[k, i] - feet[k, i - 1]
        root[i, [0, 2]] = root[i - 1, [0, 2]] - step[[0, 2]]
    # heights were measured with the pelvis at its rest height: lift/lower it so the lowest foot
    # point touches the floor; start above the rest pelvis's ground position
    root[:, 1] = sk.offsets[0][1] - feet[:, :, 1].min(axis=0)
    root[:, [0, 2]] += sk.offsets[0][[0, 2]]
    return Clip(fps, sk, Q.make_continuous(rot, axis=0), root, start_frame=start_frame,
                meta={"name": "demo_walk", "source": "motionrefit_addon.demo.walk"})
