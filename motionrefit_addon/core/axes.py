"""Axes and units: the single place that converts between Blender and model space.

* **Model space** (core, training data, ONNX models, BVH after import): Y-up, metres,
  rest body facing +Z, left +X (SMPL-X's native frame).
* **Blender space**: Z-up, metres (scene units), front view looking along +Y.

``BLENDER_FROM_MODEL`` maps model vectors to Blender: ``(x, y, z) -> (x, -z, y)``;
``MODEL_FROM_BLENDER`` is its inverse/transpose: ``(x, y, z) -> (x, z, -y)``.
Frame rates: clips keep their own rate (``Clip.fps``); the network runs at ``MODEL_FPS``.
"""
from __future__ import annotations

import numpy as np

from . import quaternion as Q

BLENDER_FROM_MODEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
MODEL_FROM_BLENDER = BLENDER_FROM_MODEL.T.copy()
#: Quaternion of BLENDER_FROM_MODEL (+90 degrees about X).
Q_BLENDER_FROM_MODEL = Q.from_matrix(BLENDER_FROM_MODEL)

MODEL_FPS = 10.0   #: rate the denoiser runs at (the reference's 10 fps)
UP_AXIS = 1        #: index of "up" in model space (Y)


def points_to_blender(p: np.ndarray) -> np.ndarray:
    """``(..., 3)`` model-space points/vectors -> Blender space."""
    return np.asarray(p, dtype=np.float64) @ BLENDER_FROM_MODEL.T


def points_from_blender(p: np.ndarray) -> np.ndarray:
    """``(..., 3)`` Blender-space points/vectors -> model space."""
    return np.asarray(p, dtype=np.float64) @ MODEL_FROM_BLENDER.T


def rotations_to_blender(q: np.ndarray) -> np.ndarray:
    """Conjugate model-space rotations ``(..., 4)`` into Blender space: ``C q C^-1``."""
    c = np.broadcast_to(Q_BLENDER_FROM_MODEL, np.shape(q))
    return Q.multiply(Q.multiply(c, q), Q.conjugate(c))


def rotations_from_blender(q: np.ndarray) -> np.ndarray:
    """Conjugate Blender-space rotations ``(..., 4)`` into model space."""
    c = np.broadcast_to(Q_BLENDER_FROM_MODEL, np.shape(q))
    return Q.multiply(Q.multiply(Q.conjugate(c), q), c)
