"""The per-window canonical frame, shared by training and the add-on.

A window of keypoints is expressed relative to its **first frame**: translate so the
first frame's pelvis is above the origin on the ground plane (x and z removed, height kept),
and rotate about the up axis (Y) to remove the first frame's heading, so the body faces +Z.
Only the heading is removed (pitch and roll stay), as in the reference method.

The heading is measured from the keypoints themselves (the hip axis), so originals and
generated windows are canonicalised by exactly the same rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import JOINT_INDEX

_PELVIS, _LHIP, _RHIP = 0, JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]


def heading(kp_frame: np.ndarray) -> np.ndarray:
    """Heading angle(s) (radians, about +Y) of ``(..., 28, 3)`` keypoint frames.

    The body's left is ``left_hip - right_hip``; its forward is ``left x up``; the heading is
    ``atan2(forward.x, forward.z)`` (0 when facing +Z)."""
    left = kp_frame[..., _LHIP, :] - kp_frame[..., _RHIP, :]
    # forward = left x up with up = (0, 1, 0): (-left_z, 0, left_x)... (l x y) = (-l_z, 0, l_x)
    fx, fz = -left[..., 2], left[..., 0]
    return np.arctan2(fx, fz)


def yaw_matrix(angle) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` about +Y by ``angle`` radians."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


@dataclass(frozen=True)
class WindowFrame:
    """The rigid ground-plane transform of one window: canonical = R_y(-yaw) (p - origin)."""

    origin: np.ndarray  # (3,), y == 0
    yaw: float

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """World ``(..., 3)`` points -> canonical."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ yaw_matrix(-self.yaw).T

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Canonical ``(..., 3)`` points -> world."""
        return np.asarray(points, dtype=np.float64) @ yaw_matrix(self.yaw).T + self.origin


def window_frame(kp: np.ndarray) -> WindowFrame:
    """The canonical frame of a window ``(F, 28, 3)`` (or a single ``(28, 3)`` frame): its first frame."""
    first = kp[0] if kp.ndim == 3 else kp
    origin = np.array([first[_PELVIS, 0], 0.0, first[_PELVIS, 2]])
    return WindowFrame(origin, float(heading(first)))


def canonicalize(kp: np.ndarray) -> tuple[np.ndarray, WindowFrame]:
    """``(F, 28, 3)`` world keypoints -> (canonical keypoints, the frame used)."""
    frame = window_frame(kp)
    return frame.to_canonical(kp), frame
