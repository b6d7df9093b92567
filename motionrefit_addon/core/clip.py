"""``Clip``: a motion on the SMPL-X tree, the value that flows through the whole pipeline.

Action -> Clip -> keypoints -> ... -> keypoints -> fit -> Clip -> Action / USD / BVH.
Axes and units: see :mod:`motionrefit_addon.core.axes` (model space, Y-up, metres).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import quaternion as Q
from .skeleton import NUM_JOINTS, Skeleton, neutral_skeleton


@dataclass(frozen=True)
class Clip:
    """A motion clip.

    * ``fps``: frames per second of the clip (e.g. 24, 25, 30, 50, 60, 120).
    * ``skeleton``: the rest skeleton (:class:`~motionrefit_addon.core.skeleton.Skeleton`).
    * ``rotations``: ``(F, 55, 4)`` float64 unit quaternions (w, x, y, z): each joint's local
      rotation relative to its world-aligned rest frame (SMPL-X convention; joint 0 is the
      global orientation).
    * ``root_positions``: ``(F, 3)`` float64 world position of the pelvis joint, metres, Y-up.
      (At rest, ``root_positions == skeleton.offsets[0]``.)
    * ``start_frame``: the number of the first frame in the source's own frame numbering
      (Blender actions usually start at 1).
    * ``meta``: free-form labels (source file, content/style labels, ...).
    """

    fps: float
    skeleton: Skeleton
    rotations: np.ndarray
    root_positions: np.ndarray
    start_frame: int = 0
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        rot = np.array(self.rotations, dtype=np.float64)
        root = np.array(self.root_positions, dtype=np.float64)
        if rot.ndim != 3 or rot.shape[1:] != (NUM_JOINTS, 4):
            raise ValueError(f"rotations must be (frames, 55, 4), got {rot.shape}")
        if root.shape != (rot.shape[0], 3):
            raise ValueError(f"root_positions must be ({rot.shape[0]}, 3), got {root.shape}")
        if not (np.isfinite(rot).all() and np.isfinite(root).all()):
            raise ValueError("Clip contains non-finite rotations or positions")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        # Normalise only quaternions that are not unit already, so rebuilding a clip
        # (``with_``/``slice``) keeps its rotations bit-identical.
        norms = np.linalg.norm(rot, axis=-1)
        off = np.abs(norms - 1.0) > 1e-12
        if off.any():
            rot[off] = Q.normalize(rot[off])
        rot.setflags(write=False)
        root.setflags(write=False)
        object.__setattr__(self, "rotations", rot)
        object.__setattr__(self, "root_positions", root)
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    @property
    def frame_numbers(self) -> np.ndarray:
        return np.arange(self.start_frame, self.start_frame + self.num_frames)

    def with_(self, **changes) -> "Clip":
        """A copy with some fields replaced (``dataclasses.replace``)."""
        return replace(self, **changes)

    def slice(self, start: int, stop: int) -> "Clip":
        """Frames ``[start, stop)`` by index (not by frame number)."""
        return replace(self, rotations=self.rotations[start:stop],
                       root_positions=self.root_positions[start:stop],
                       start_frame=self.start_frame + start)

    @staticmethod
    def rest(num_frames: int = 1, fps: float = 30.0, skeleton: Skeleton | None = None) -> "Clip":
        """A clip standing in the rest pose (T-pose)."""
        sk = skeleton or neutral_skeleton()
        return Clip(fps, sk, Q.identity((num_frames, NUM_JOINTS)),
                    np.tile(sk.offsets[0], (num_frames, 1)))
