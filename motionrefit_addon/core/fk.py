"""Forward kinematics: Clip -> joint positions and the 28 keypoints (vectorised over frames)."""
from __future__ import annotations

import numpy as np

from . import quaternion as Q
from .clip import Clip
from .skeleton import KEYPOINT_JOINTS, PARENTS, Skeleton


def forward_kinematics_arrays(skeleton: Skeleton, rotations: np.ndarray, root_positions: np.ndarray,
                              joints: int | None = None):
    """FK on raw arrays.

    ``rotations (F, 55, 4)`` local quaternions, ``root_positions (F, 3)``. Returns
    ``(positions (F, J, 3), global_rotmats (F, J, 3, 3))`` for the first ``joints`` joints
    (all 55 by default); parents always precede children in SMPL-X order.
    """
    n = len(PARENTS) if joints is None else joints
    local = Q.to_matrix(rotations[:, :n])
    F = rotations.shape[0]
    glob = np.empty((F, n, 3, 3))
    pos = np.empty((F, n, 3))
    off = skeleton.offsets
    for j in range(n):
        p = PARENTS[j]
        if p < 0:
            glob[:, j] = local[:, j]
            pos[:, j] = root_positions
        else:
            glob[:, j] = glob[:, p] @ local[:, j]
            pos[:, j] = pos[:, p] + glob[:, p] @ off[j]
    return pos, glob


def joint_positions(clip: Clip) -> np.ndarray:
    """``(F, 55, 3)`` world joint positions, metres, Y-up."""
    return forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions)[0]


def keypoints(clip: Clip) -> np.ndarray:
    """``(F, 28, 3)`` MotionReFit keypoints (float64, metres, Y-up), reference order."""
    # Joints up to right_ring1 (49) are needed; compute the prefix only.
    pos, _ = forward_kinematics_arrays(clip.skeleton, clip.rotations, clip.root_positions,
                                       joints=max(KEYPOINT_JOINTS) + 1)
    return pos[:, list(KEYPOINT_JOINTS)]
