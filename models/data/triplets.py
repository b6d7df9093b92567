"""Online, seeded training triplets (original, edited, instruction) and coordinator windows.

:class:`TripletSampler` mixes four generators with configurable ratios (:class:`TripletConfig`):

1. ``body_part`` (MotionCutMix): a source window from the whole split, a target window from an
   annotated content, ``edited = BLD(source, target, target's mask)``; the instruction names the
   target content (and the part when its phrase does not).
2. ``style``: the same content in ``normal`` and in style X, the X take DTW-aligned onto the normal
   take so the windows start at the same phase (then the X take keeps its own speed); with probability ``style_half_prob`` only one half changes: the
   other half of *both* motions is replaced by the same extra motion (BLD), and the instruction
   names the style and the half.
3. ``adjust``: procedural fine-grained edits of real windows (:mod:`models.data.adjust`: arm
   height, elbow/knee bend, lean, head, arm swing, speed, stride) with exact instructions.
4. ``temporal``: one of the above applied only on a span of a virtual K-window sequence
   (K in 2..4, the add-on's windowing: 16 frames, stride 14), with smooth ramps; the returned
   window is window ``k`` of the sequence, its progress indicator is that window's
   (:func:`motionrefit_addon.core.windows.progress_indicators`) and the instruction says when.

``fixed_pairs_only=True`` turns MotionCutMix off (the ablation): only real pairs, i.e. style
pairs normal -> X (whole body, DTW-aligned, no extra blending) and the paired arm contents of
dataset-2 (wave-/raise-up- left/right/both, same style, DTW-aligned).

Windows are ``WINDOW`` = 16 frames at ``MODEL_FPS`` = 10 from the model-rate corpus; outputs are
canonical keypoints, each window canonicalised by its own first frame (core canonical rule).
``TripletSampler(length=L)`` builds sequence triplets of ``L`` frames the same way (the evaluation's
multi-window cases); training uses the default, one window.

Model v2's augmentations (all off by default, so the first models' triplets are unchanged):

* ``source_context_prob``: that share of non-temporal triplets starts from the *original's* first two
  frames and ramps the edit in over ``ramp_frames`` frames after them (progress 0), as the sampler's first
  window does (it has only the source's frames as context). Without it every training context already
  carries the edit, and the model learns to continue its context instead of reading the instruction.
* ``speed_prob``: that share of body-part and adjustment sources plays at a random speed in
  ``speed_range`` (log-uniform), so slow walks are as common as the corpus's brisk ones; the edit's own
  motion (the target part, the adjustment) is not time-scaled. Style pairs and speed adjustments keep their
  takes' own timing (speed is what they are about).
* ``mirror_prob``: that share of triplets is mirrored (x -> -x, left and right keypoints swapped, and the
  words "left"/"right" swapped in the instruction), so every sided phrasing is seen for both sides.

Every triplet also carries ``parts`` (n, 5): which of :data:`~motionrefit_addon.core.skeleton.EDIT_PARTS`
the edit changed (:func:`changed_parts`: local joint rotations, the root's path), the target of model v2's
part head.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.canonical import heading, yaw_matrix
from motionrefit_addon.core.skeleton import EDIT_PARTS, KEYPOINT_MIRROR
from motionrefit_addon.core.windows import CONTEXT, STRIDE, WINDOW, progress_indicators

from . import adjust as A
from .blend import blend_rotations, body_keypoints
from .corpus import Corpus
from .dtw import align_onto
from .instructions import Instructions
from .masks import MaskTable
from .splits import split_ids

KINDS = ("body_part", "style", "adjust", "temporal")
#: Contents whose phrasing already names the body part (so the part is not named again).
PART_IN_PHRASE = frozenset({"wave-left-hand", "wave-right-hand", "wave-both-hands", "raise-up-left-hand",
                            "raise-up-right-hand", "raise-up-both-hands", "byebye"})
#: dataset-2's real arm pairs (same style, different arm), used by ``fixed_pairs_only``.
PAIRED_GROUPS = (("wave-left-hand", "wave-right-hand", "wave-both-hands"),
                 ("raise-up-left-hand", "raise-up-right-hand", "raise-up-both-hands"))
_FEET = [7, 8, 10, 11]  # ankles and feet in the 28-vector
_Y = np.array([0.0, 1.0, 0.0])
#: a part counts as changed by the edit (the part head's labels) when one of its joints' local rotation differs
#: from the original's by more than this on average over the window (degrees); the root when its canonical
#: path moves more than ``ROOT_THRESHOLD_M`` on average or the pelvis turns by more than the angle
PART_THRESHOLD_DEG = 8.0
ROOT_THRESHOLD_M = 0.05
#: joints (of the 22-joint body) of each part: the keypoints of EDIT_PARTS that are joints
PART_JOINTS = {name: [j for j in idx if j < 22] for name, idx in EDIT_PARTS.items()}
_SIDE_WORDS = re.compile(r"(?<![A-Za-z])(leftwards|rightwards|left|right)(?![A-Za-z])", re.IGNORECASE)
_SWAP = {"left": "right", "right": "left", "leftwards": "rightwards", "rightwards": "leftwards"}


@dataclass(frozen=True)
class TripletConfig:
    """Sampler settings. ``ratios``: relative weight of each kind (normalised; 0 disables it)."""

    ratios: dict = field(default_factory=lambda: {"body_part": 0.4, "style": 0.25, "adjust": 0.2, "temporal": 0.15})
    alpha_range: tuple[float, float] = (0.3, 0.7)   # soft-joint slerp weight, per sample
    style_half_prob: float = 0.5                      # style edit restricted to the upper or lower half
    style_partners: int = 3                           # normal takes paired with each style take
    name_part_prob: float = 0.5                       # name the part for contents whose phrase does not
    progress_jitter: float = 0.02                     # uniform +- jitter on progress indicators
    temporal_windows: tuple[int, int] = (2, 4)        # K range of the virtual sequence
    temporal_ramp: float = 3.0                        # frames of the smooth blend in/out
    fixed_pairs_only: bool = False                    # MotionCutMix off (ablation)
    keep_timing: bool = True                          # paired takes: DTW-aligned start, own speed
    seed: int = 0                                     # pairing of style takes (not the sampling rng)
    source_context_prob: float = 0.0                  # v2: start from the original's frames, edit ramps in
    ramp_frames: tuple[int, int] = (2, 6)             # v2: frames of that ramp after the context
    speed_prob: float = 0.0                           # v2: time-scale the source of body-part/adjust edits
    speed_range: tuple[float, float] = (0.6, 1.4)     # v2: its speed factors (log-uniform)
    mirror_prob: float = 0.0                          # v2: mirror the triplet, swapping left/right words
    donor_style_match_prob: float = 0.0               # v2: body-part donor of the source's own style (a normal
                                                      # walk gets a normal wave, an elderly walk an elderly one)
    donor_normal_prob: float = 0.0                    # v2: body-part donor of the normal style: an instruction
                                                      # that names no style ("wave with the right hand") means
                                                      # the neutral take, not the mixture of every style's
    donor_normal_min_takes: int = 5                   # ... for contents with this many normal takes (dataset-1's
                                                      # single normal take per content would be one donor)

    @classmethod
    def from_dict(cls, d: dict | None) -> "TripletConfig":
        d = dict(d or {})
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown triplet settings {sorted(unknown)}; known: {sorted(known)}")
        for k in ("alpha_range", "temporal_windows", "ramp_frames", "speed_range"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def kind_probabilities(self) -> tuple[tuple[str, ...], np.ndarray]:
        ratios = {"body_part": 0.5, "style": 0.5} if self.fixed_pairs_only else dict(self.ratios)
        unknown = set(ratios) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown triplet kinds {sorted(unknown)}; known: {KINDS}")
        kinds = tuple(k for k in KINDS if ratios.get(k, 0) > 0)
        if not kinds:
            raise ValueError("all triplet ratios are zero")
        p = np.array([ratios[k] for k in kinds], dtype=np.float64)
        return kinds, p / p.sum()


# --------------------------------------------------------------------------------------
# Batched helpers
# --------------------------------------------------------------------------------------
def canonicalize_windows(kp: np.ndarray) -> np.ndarray:
    """``(n, W, 28, 3)`` world keypoints -> canonical, each window by its own first frame
    (the rule of :func:`motionrefit_addon.core.canonical.canonicalize`, vectorised)."""
    kp = np.asarray(kp, dtype=np.float64)
    first = kp[:, 0]
    origin = np.stack([first[:, 0, 0], np.zeros(len(kp)), first[:, 0, 2]], axis=-1)
    rot = yaw_matrix(-heading(first))  # (n, 3, 3)
    local = (kp - origin[:, None, None, :]).reshape(len(kp), -1, 3)
    return np.matmul(local, rot.transpose(0, 2, 1)).reshape(kp.shape)


def _root_heading(q0: np.ndarray) -> np.ndarray:
    """Heading (radians about +Y, 0 = facing +Z) of pelvis orientations ``(..., 4)``."""
    fwd = Q.rotate(q0, np.array([0.0, 0.0, 1.0]))
    return np.arctan2(fwd[..., 0], fwd[..., 2])


def align_to_first_frame(rot: np.ndarray, root: np.ndarray, ref_rot: np.ndarray, ref_root: np.ndarray):
    """Move windows ``rot (m, W, J, 4)``, ``root (m, W, 3)`` rigidly on the ground plane (yaw + xz
    shift) so their first frame's pelvis heading and xz position match ``ref_*``'s first frame.
    Blends and temporal cross-fades then mix trajectories that start together."""
    delta = _root_heading(ref_rot[:, 0, 0]) - _root_heading(rot[:, 0, 0])  # (m,)
    q = Q.from_axis_angle(delta[:, None] * _Y)  # (m, 4)
    out_rot = rot.copy()
    out_rot[:, :, 0] = Q.multiply(q[:, None], rot[:, :, 0])
    start = root[:, :1] * np.array([1.0, 0.0, 1.0])
    ref_start = ref_root[:, :1] * np.array([1.0, 0.0, 1.0])
    out_root = np.matmul(root - start, yaw_matrix(delta).transpose(0, 2, 1)) + ref_start
    return out_rot, out_root


def mirror_windows(kp: np.ndarray) -> np.ndarray:
    """Mirror image of canonical keypoints ``(..., 28, 3)``: x negated, left and right keypoints swapped.
    A canonical window stays canonical (pelvis at the origin, first frame facing +Z)."""
    out = np.array(kp)[..., list(KEYPOINT_MIRROR), :]
    out[..., 0] *= -1.0
    return out


def swap_sides(text: str) -> str:
    """``text`` with the words left/right (and leftwards/rightwards) swapped, keeping their capitals."""
    def repl(m):
        word = m.group(0)
        new = _SWAP[word.lower()]
        return new.capitalize() if word[0].isupper() else new
    return _SIDE_WORDS.sub(repl, text)


def changed_parts(edit_rot: np.ndarray, orig_rot: np.ndarray, edited: np.ndarray, original: np.ndarray) -> np.ndarray:
    """``(n, len(EDIT_PARTS))`` float32 0/1: the parts the edit changed. ``*_rot (n, 16, 22, 4)`` local joint
    rotations, ``edited``/``original`` ``(n, 16, 28, 3)`` canonical keypoints. A limb or the torso counts when
    one of its joints turns by more than :data:`PART_THRESHOLD_DEG` on average over the window (local
    rotations: a bent spine does not mark the arms it carries); the root when its canonical path moves by
    more than :data:`ROOT_THRESHOLD_M` on average or the pelvis turns by more than the angle."""
    dot = np.abs(np.sum(edit_rot * orig_rot, axis=-1)).clip(0.0, 1.0)
    angle = np.degrees(2.0 * np.arccos(dot)).mean(axis=1)          # (n, 22) mean over frames
    out = np.zeros((len(edited), len(EDIT_PARTS)), np.float32)
    for k, name in enumerate(EDIT_PARTS):
        if name == "root":
            path = np.linalg.norm(edited[..., 0, :] - original[..., 0, :], axis=-1).mean(-1)
            out[:, k] = (path > ROOT_THRESHOLD_M) | (angle[:, 0] > PART_THRESHOLD_DEG)
        else:
            out[:, k] = angle[:, PART_JOINTS[name]].max(-1) > PART_THRESHOLD_DEG
    return out


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def span_weights(frames: np.ndarray, begin: np.ndarray, end: np.ndarray, ramp: float) -> np.ndarray:
    """Edit weight in ``[0, 1]`` of sequence frames ``(m, W)`` for spans ``[begin, end)`` ``(m,)``:
    1 inside, 0 outside, smooth ramps of ``ramp`` frames centred on the span's edges."""
    b = np.asarray(begin, dtype=np.float64)[:, None]
    e = np.asarray(end, dtype=np.float64)[:, None]
    up = _smoothstep((frames - (b - ramp / 2)) / ramp)
    down = _smoothstep(((e + ramp / 2) - frames) / ramp)
    return np.minimum(up, down)


def crossfade(orig_rot, orig_root, edit_rot, edit_root, weight):
    """Per-frame blend of an edit into the original: rotations slerp by ``weight (m, W)``; the
    root's ground-plane velocity is blended and integrated from the original's first frame (no
    sliding when trajectories diverge) and its height is blended directly."""
    rot = Q.slerp(orig_rot, edit_rot, np.broadcast_to(weight[:, :, None], orig_rot.shape[:-1]))
    w = weight[:, :, None]
    vel = np.diff(orig_root, axis=1) * (1 - w[:, 1:]) + np.diff(edit_root, axis=1) * w[:, 1:]
    root = np.concatenate([orig_root[:, :1], orig_root[:, :1] + np.cumsum(vel, axis=1)], axis=1)
    root[..., 1] = orig_root[..., 1] * (1 - weight) + edit_root[..., 1] * weight
    return rot, root


@dataclass
class _Batch:
    """Intermediate arrays of one generator call (m samples)."""

    orig_rot: np.ndarray
    orig_root: np.ndarray
    orig_kp: np.ndarray
    edit_rot: np.ndarray
    edit_root: np.ndarray
    instruction: list
    progress: np.ndarray
    kind: list
    detail: list
    source_id: list
    target_id: list
    ground_fix: np.ndarray
    weight: np.ndarray

    @classmethod
    def of(cls, kind: str, orig: tuple, edit: tuple, *, instruction, progress, detail, source_id, target_id,
           ground_fix: np.ndarray | None = None, weight: np.ndarray | None = None) -> "_Batch":
        """One generator's batch: ``orig = (rot, root, kp)``, ``edit = (rot, root)``, every sample of ``kind``;
        ``ground_fix`` defaults to none, ``weight`` to the full edit on every frame."""
        m, frames = orig[0].shape[:2]
        return cls(*orig, *edit, list(instruction), progress, [kind] * m, list(detail), list(source_id),
                   list(target_id), np.zeros(m, dtype=bool) if ground_fix is None else ground_fix,
                   np.ones((m, frames)) if weight is None else weight)

    @staticmethod
    def place(parts: list["_Batch"], orders: list[np.ndarray]) -> "_Batch":
        """One batch with ``parts[i]``'s samples at positions ``orders[i]`` (a partition of ``0..n-1``)."""
        n = sum(len(o) for o in orders)
        out = {}
        for name in _Batch.__dataclass_fields__:
            first = getattr(parts[0], name)
            if isinstance(first, list):
                merged = [None] * n
                for p, o in zip(parts, orders):
                    for i, v in zip(o, getattr(p, name)):
                        merged[i] = v
            else:
                merged = np.empty((n,) + first.shape[1:], dtype=first.dtype)
                for p, o in zip(parts, orders):
                    merged[o] = getattr(p, name)
            out[name] = merged
        return _Batch(**out)


class _WindowSource:
    """Window gathering from a :class:`Corpus` (model rate)."""

    def __init__(self, corpus: Corpus, length: int = WINDOW):
        self.corpus = corpus
        self.skeleton = corpus.skeleton
        self.length = int(length)
        self.frame_offsets = np.arange(self.length)

    def random_windows(self, pool: np.ndarray, m: int, rng: np.random.Generator, *, by_windows: bool = True,
                       min_length: int | None = None):
        """``m`` random (clip index, start) from clip indices ``pool``; clips weighted by their
        number of windows (``by_windows``) or uniformly. ``min_length``: frames needed from the start
        (default: the source's ``length``)."""
        min_length = self.length if min_length is None else min_length
        lengths = self.corpus.lengths[pool]
        ok = lengths >= min_length
        if not np.any(ok):
            raise ValueError(f"no clip of at least {min_length} frames in this pool")
        pool, lengths = pool[ok], lengths[ok]
        p = None
        if by_windows:
            p = (lengths - min_length + 1).astype(np.float64)
            p /= p.sum()
        clips = pool[rng.choice(len(pool), size=m, p=p)]
        starts = np.floor(rng.random(m) * (self.corpus.lengths[clips] - min_length + 1)).astype(np.int64)
        return clips, starts

    def gather(self, clips: np.ndarray, starts: np.ndarray):
        """``(rot (m, W, 22, 4), root (m, W, 3), kp (m, W, 28, 3))`` float64 windows (``W = length``)."""
        idx = (self.corpus.starts[clips] + starts)[:, None] + self.frame_offsets
        c = self.corpus
        return (c.rotations[idx].astype(np.float64), c.root[idx].astype(np.float64),
                c.keypoints[idx].astype(np.float64))

    def gather_scaled(self, clips: np.ndarray, starts: np.ndarray, speed: np.ndarray):
        """:meth:`gather`, with sample ``i`` played ``speed[i]`` times as fast from ``starts[i]`` (fractional
        frames; keypoints by FK). Samples at speed 1 are gathered exactly."""
        rot, root, kp = self.gather(clips, starts)
        scaled = np.flatnonzero(speed != 1.0)
        if len(scaled):
            frames = starts[scaled, None] + speed[scaled, None] * self.frame_offsets
            rot[scaled], root[scaled] = self.gather_fractional(clips[scaled], frames)
            kp[scaled] = body_keypoints(self.skeleton, rot[scaled], root[scaled])
        return rot, root, kp

    def gather_fractional(self, clips: np.ndarray, frames: np.ndarray):
        """Windows at fractional in-clip frames ``(m, W)`` (slerp rotations, lerp root)."""
        c = self.corpus
        last = (c.lengths[clips] - 1)[:, None]
        frames = np.clip(frames, 0, last)
        f0 = np.floor(frames).astype(np.int64)
        f1 = np.minimum(f0 + 1, last)
        w = frames - f0
        base = c.starts[clips][:, None]
        r0, r1 = c.rotations[base + f0].astype(np.float64), c.rotations[base + f1].astype(np.float64)
        rot = Q.slerp(r0, r1, np.broadcast_to(w[:, :, None], r0.shape[:-1]))
        root = c.root[base + f0] * (1 - w[..., None]) + c.root[base + f1] * w[..., None]
        return rot, root.astype(np.float64)

    def progress(self, clips: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Relative position of each window in its clip, in ``[0, 0.9]`` (the inference convention)."""
        span = np.maximum(self.corpus.lengths[clips] - self.length, 1)
        return 0.9 * np.minimum(starts / span, 1.0)


class TripletSampler:
    """Training triplets for one split.

    ``TripletSampler(split="train")`` loads the split's clips from the prepared corpus; pass
    ``corpus=`` to use clips already in memory (tests). ``sample(n, rng)`` returns::

        edited      (n, 16, 28, 3) float32  canonical keypoints (metres) of the edited window
        original    (n, 16, 28, 3) float32  canonical keypoints of the original window
        instruction list[str]
        progress    (n,) float32           progress indicator of the window, in [0, 1)
        kind        list[str]              body_part / style / adjust / temporal
        detail      list[str]              e.g. "style:old:upper", "adjust:raise_arm:left:large"
        source_id, target_id  list[str]    clip ids of the original and of the edit's source motion
        edit_weight (n, 16) float32        per-frame weight of the edit (1 except temporal ramps)

    ``length`` (default one window, 16 frames): *sequence* triplets of that many frames instead (the
    evaluation's multi-window cases, e.g. 44 = 3 windows), every array's 16 becoming ``length``; only clips
    (and style pairs, arm pairs) holding ``length`` frames are drawn, and temporal triplets (one window of a
    virtual sequence) are not available. At the default length the triplets are exactly the first models'.
    """

    def __init__(self, corpus: Corpus | None = None, split: str = "train", config: TripletConfig | None = None,
                 masks: MaskTable | None = None, length: int = WINDOW):
        self.split = split
        self.config = config or TripletConfig()
        self.length = int(length)
        if self.length < WINDOW:
            raise ValueError(f"triplets span at least one window ({WINDOW} frames), got length {length}")
        self.corpus = corpus if corpus is not None else Corpus.load(split_ids(split))
        self.instructions = Instructions(split)
        self.masks = masks or MaskTable.load()
        self.windows = _WindowSource(self.corpus, self.length)
        self.kinds, self.kind_p = self.config.kind_probabilities()
        if self.length != WINDOW and "temporal" in self.kinds:
            raise ValueError(f"temporal triplets are one window of a virtual sequence ({WINDOW} frames); "
                             f"set the 'temporal' ratio to 0 for sequence triplets of {self.length} frames")
        labels = self.corpus.labels
        self.all_clips = np.arange(len(self.corpus))
        long_enough = self.corpus.lengths >= self.length   # every clip at the default length (a corpus rule)
        self.by_content: dict[str, np.ndarray] = {}
        for c in sorted({lab.content for lab in labels}):
            clips = self.corpus.select(lambda lab, c=c: lab.content == c)
            clips = clips[long_enough[clips]]
            if len(clips):
                self.by_content[c] = clips
        self.annotated = [c for c in self.by_content if self.masks.for_content(c) is not None]
        self.by_content_style: dict[tuple[str, str], np.ndarray] = {}
        for c in self.annotated:
            for i in self.by_content[c]:
                self.by_content_style.setdefault((c, labels[int(i)].style), []).append(int(i))
        self.by_content_style = {k: np.array(v) for k, v in self.by_content_style.items()}
        self.normal_donors = {c: pool for (c, style), pool in self.by_content_style.items()
                              if style == "normal" and len(pool) >= self.config.donor_normal_min_takes}
        self.adjust_pools = {name: self.corpus.select(lambda lab, a=adj: a.applies(lab.content))
                             for name, adj in A.ADJUSTMENTS.items()}
        self.adjust_pools = {name: pool[long_enough[pool]] for name, pool in self.adjust_pools.items()}
        self._warp_cache: dict[tuple[int, int], np.ndarray] = {}
        self._build_style_pairs()
        self._build_arm_pairs()
        self._check_available()

    # -- set-up -------------------------------------------------------------------------
    def _build_style_pairs(self) -> None:
        """Pairs (normal clip, style clip) of one dataset and content, grouped by (dataset, style)."""
        rng = np.random.default_rng(self.config.seed)
        normals: dict[tuple[str, str], list[int]] = {}
        for i, lab in enumerate(self.corpus.labels):
            if lab.style == "normal":
                normals.setdefault((lab.dataset, lab.content), []).append(i)
        self.style_pairs: dict[tuple[str, str], list[tuple[int, int]]] = {}
        for i, lab in enumerate(self.corpus.labels):
            partners = normals.get((lab.dataset, lab.content))
            if lab.style == "normal" or not partners:
                continue
            k = min(self.config.style_partners, len(partners))
            for j in rng.choice(len(partners), size=k, replace=False):
                self.style_pairs.setdefault((lab.dataset, lab.style), []).append((partners[int(j)], i))
        lengths = self.corpus.lengths
        if self.length != WINDOW:   # sequence triplets: both takes must hold the whole sequence
            self.style_pairs = {k: kept for k, v in self.style_pairs.items()
                                if (kept := [p for p in v if min(lengths[p[0]], lengths[p[1]]) >= self.length])}
        self.style_keys = sorted(self.style_pairs)

    def _build_arm_pairs(self) -> None:
        """dataset-2 clips by (content, style) for the real arm pairs."""
        self.arm_cells: dict[tuple[str, str], np.ndarray] = {}
        for group in PAIRED_GROUPS:
            for c in group:
                for i in self.by_content.get(c, []):   # (clips holding ``length`` frames)
                    lab = self.corpus.labels[i]
                    self.arm_cells.setdefault((c, lab.style), [])
                    self.arm_cells[(c, lab.style)].append(int(i))
        self.arm_cells = {k: np.array(v) for k, v in self.arm_cells.items()}
        self.arm_pairs = []  # (source content, target content, style) with clips of both
        for group in PAIRED_GROUPS:
            for src in group:
                for tgt in group:
                    if src == tgt:
                        continue
                    for style in sorted({s for (c, s) in self.arm_cells if c == src}):
                        if (tgt, style) in self.arm_cells:
                            self.arm_pairs.append((src, tgt, style))

    def _check_available(self) -> None:
        need = {"body_part": (self.arm_pairs if self.config.fixed_pairs_only else self.annotated),
                "style": self.style_keys, "adjust": [1], "temporal": [1]}
        for k in self.kinds:
            if not need[k]:
                raise ValueError(f"split {self.split!r} has no clips for {k!r} triplets "
                                 "(set its ratio to 0 or use a larger corpus)")

    def warp(self, reference: int, other: int) -> np.ndarray:
        """DTW map of clip ``other`` onto clip ``reference`` (cached): fractional frames ``(len(reference),)``."""
        key = (reference, other)
        if key not in self._warp_cache:
            c = self.corpus
            self._warp_cache[key] = align_onto(c.keypoints[c.clip_slice(reference)], c.keypoints[c.clip_slice(other)])
        return self._warp_cache[key]

    def corresponding_frames(self, ref_clips: np.ndarray, other_clips: np.ndarray, ref_starts: np.ndarray) -> np.ndarray:
        """Fractional frames ``(m, 16)`` of ``other_clips`` matching the windows of ``ref_clips`` at
        ``ref_starts``. With ``keep_timing`` (default) DTW only places the window's start (same phase,
        so the context frames correspond) and the other take then plays at its own speed (an old
        person's walk stays slow); otherwise every frame follows the DTW map."""
        out = np.empty((len(ref_clips), self.length))
        for i, (a, b, s) in enumerate(zip(ref_clips, other_clips, ref_starts)):
            warp = self.warp(int(a), int(b))
            if self.config.keep_timing:
                last_start = self.corpus.lengths[b] - self.length
                out[i] = min(warp[s], last_start) + np.arange(self.length)
            else:
                out[i] = warp[s:s + self.length]
        return out

    def precompute_alignments(self, cache_file: Path | None = None, progress: bool = False) -> int:
        """Compute the DTW alignment of every style pair now (otherwise each is computed on first
        use), loading/saving them in ``cache_file`` (an npz keyed ``"<reference id>|<other id>"``,
        valid for one corpus version), so later samplers and data-loader workers skip the work.
        Returns the number computed."""
        pairs = sorted({p for v in self.style_pairs.values() for p in v})
        ids = self.corpus.ids
        stored = {}
        if cache_file is not None and Path(cache_file).exists():
            with np.load(cache_file) as z:
                if "__corpus_version__" in z.files and str(z["__corpus_version__"]) == self.corpus.version:
                    stored = {k: z[k] for k in z.files if k != "__corpus_version__"}
        computed = 0
        for ref, other in pairs:
            key = f"{ids[ref]}|{ids[other]}"
            if key in stored and len(stored[key]) == self.corpus.lengths[ref]:
                self._warp_cache[(ref, other)] = stored[key]
            else:
                stored[key] = self.warp(ref, other)
                computed += 1
        if cache_file is not None and computed:
            tmp = Path(cache_file).with_suffix(".tmp.npz")
            np.savez(tmp, __corpus_version__=np.array(self.corpus.version), **stored)
            os.replace(tmp, cache_file)
        return computed

    def use_alignments(self, stored: dict) -> int:
        """Take DTW alignments ``{"<reference id>|<other id>": warp}`` (a corpus pack's, or the cache file's)
        for the style pairs they cover; entries of other clips or lengths are ignored. Returns how many."""
        index = {cid: i for i, cid in enumerate(self.corpus.ids)}
        used = 0
        for key, warp in stored.items():
            ref_id, _, other_id = key.partition("|")
            ref, other = index.get(ref_id), index.get(other_id)
            if ref is not None and other is not None and len(warp) == self.corpus.lengths[ref]:
                self._warp_cache[(ref, other)] = np.asarray(warp)
                used += 1
        return used

    # -- generators -----------------------------------------------------------------------
    def _speeds(self, m: int, rng: np.random.Generator) -> np.ndarray:
        """Per-sample playback speed of a source window: 1, or with ``speed_prob`` log-uniform in ``speed_range``."""
        speed = np.ones(m)
        if self.config.speed_prob > 0:
            on = rng.random(m) < self.config.speed_prob
            lo, hi = self.config.speed_range
            speed[on] = np.exp(rng.uniform(np.log(lo), np.log(hi), size=int(on.sum())))
        return speed

    def _source_windows(self, pool: np.ndarray, m: int, rng: np.random.Generator):
        """``m`` source windows from ``pool`` at :meth:`_speeds`: (clips, starts, rot, root, kp)."""
        speed = self._speeds(m, rng)
        need = int(np.ceil(speed.max(initial=1.0) * (self.length - 1))) + 1
        clips, starts = self.windows.random_windows(pool, m, rng, min_length=max(need, self.length))
        return (clips, starts) + self.windows.gather_scaled(clips, starts, speed)

    def _body_part(self, m: int, rng: np.random.Generator) -> _Batch:
        if self.config.fixed_pairs_only:
            return self._arm_pairs(m, rng)
        W = self.windows
        src_clip, src_start, s_rot, s_root, s_kp = self._source_windows(self.all_clips, m, rng)
        contents = [self.annotated[int(i)] for i in rng.integers(len(self.annotated), size=m)]
        tgt_clip = self._donors(contents, src_clip, rng)
        tgt_start = np.floor(rng.random(m) * (self.corpus.lengths[tgt_clip] - self.length + 1)).astype(np.int64)
        t_rot, t_root, _ = W.gather(tgt_clip, tgt_start)
        t_rot, t_root = align_to_first_frame(t_rot, t_root, s_rot, s_root)
        masks = [self.masks.for_content(c) for c in contents]
        hard = np.stack([mk.hard for mk in masks])[:, None]
        soft = np.stack([mk.soft for mk in masks])[:, None]
        alpha = rng.uniform(*self.config.alpha_range, size=m)[:, None, None]
        e_rot, e_root = blend_rotations(s_rot, t_rot, s_root, t_root, hard, soft, alpha)
        labels = self.corpus.labels
        instr, detail = [], []
        for i, c in enumerate(contents):
            name_part = c not in PART_IN_PHRASE and rng.random() < self.config.name_part_prob
            src_content = labels[src_clip[i]].content
            src_mask = self.masks.for_content(src_content)
            keeps = src_mask is not None and not np.any(src_mask.hard & masks[i].hard)
            instr.append(self.instructions.body_part(c, src_content, masks[i].part, name_part, rng, mention_source=keeps))
            detail.append(f"body_part:{c}:{masks[i].part}")
        return _Batch.of("body_part", (s_rot, s_root, s_kp), (e_rot, e_root), instruction=instr,
                         progress=W.progress(src_clip, src_start), detail=detail,
                         source_id=[labels[i].id for i in src_clip], target_id=[labels[i].id for i in tgt_clip])

    def _donors(self, contents: list[str], src_clip: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A donor clip per body-part sample: any clip of its content; with ``donor_normal_prob``, one of the
        normal style where the content has ``donor_normal_min_takes`` of them (:attr:`normal_donors`); otherwise,
        with ``donor_style_match_prob``, one of the source's own style where the content has one (no rng is drawn
        for either when its probability is 0, so the batches of configs without them are unchanged)."""
        labels = self.corpus.labels
        n = len(contents)
        p, q = self.config.donor_style_match_prob, self.config.donor_normal_prob
        match = rng.random(n) < p if p > 0 else np.zeros(n, bool)
        normal = rng.random(n) < q if q > 0 else np.zeros(n, bool)
        out = []
        for c, src, same, neutral in zip(contents, src_clip, match, normal):
            pool = self.normal_donors.get(c) if neutral else None
            if pool is None and same:
                pool = self.by_content_style.get((c, labels[int(src)].style))
            pool = self.by_content[c] if pool is None else pool
            out.append(pool[int(rng.integers(len(pool)))])
        return np.array(out)

    def _arm_pairs(self, m: int, rng: np.random.Generator) -> _Batch:
        """Real pairs: take A of one arm content, take B of another of the same group and style."""
        W = self.windows
        picks = [self.arm_pairs[int(i)] for i in rng.integers(len(self.arm_pairs), size=m)]
        a_clip = np.array([self.arm_cells[(s, st)][int(rng.integers(len(self.arm_cells[(s, st)])))] for s, _, st in picks])
        b_clip = np.array([self.arm_cells[(t, st)][int(rng.integers(len(self.arm_cells[(t, st)])))] for _, t, st in picks])
        a_start = np.floor(rng.random(m) * (self.corpus.lengths[a_clip] - self.length + 1)).astype(np.int64)
        a_rot, a_root, a_kp = W.gather(a_clip, a_start)
        frames = self.corresponding_frames(a_clip, b_clip, a_start)
        b_rot, b_root = W.gather_fractional(b_clip, frames)
        b_rot, b_root = align_to_first_frame(b_rot, b_root, a_rot, a_root)
        instr = [self.instructions.body_part(t, s, self.masks.for_content(t).part, False, rng, mention_source=False)
                 for s, t, _ in picks]
        labels = self.corpus.labels
        return _Batch.of("body_part", (a_rot, a_root, a_kp), (b_rot, b_root), instruction=instr,
                         progress=W.progress(a_clip, a_start), detail=[f"pair:{s}->{t}:{st}" for s, t, st in picks],
                         source_id=[labels[i].id for i in a_clip], target_id=[labels[i].id for i in b_clip])

    def _style(self, m: int, rng: np.random.Generator) -> _Batch:
        W = self.windows
        keys = [self.style_keys[int(i)] for i in rng.integers(len(self.style_keys), size=m)]
        pairs = [self.style_pairs[k][int(rng.integers(len(self.style_pairs[k])))] for k in keys]
        n_clip = np.array([p[0] for p in pairs])
        x_clip = np.array([p[1] for p in pairs])
        n_start = np.floor(rng.random(m) * (self.corpus.lengths[n_clip] - self.length + 1)).astype(np.int64)
        n_rot, n_root, n_kp = W.gather(n_clip, n_start)
        frames = self.corresponding_frames(n_clip, x_clip, n_start)
        x_rot, x_root = W.gather_fractional(x_clip, frames)
        x_rot, x_root = align_to_first_frame(x_rot, x_root, n_rot, n_root)
        half_prob = 0.0 if self.config.fixed_pairs_only else self.config.style_half_prob
        halves = [("upper" if rng.random() < 0.5 else "lower") if rng.random() < half_prob else None for _ in range(m)]
        o_rot, o_root, o_kp = n_rot, n_root, n_kp
        split = np.array([h is not None for h in halves])
        if split.any():
            idx = np.flatnonzero(split)
            k = len(idx)
            e_clip, e_start = W.random_windows(self.all_clips, k, rng)
            e_rot, e_root, _ = W.gather(e_clip, e_start)
            e_rot, e_root = align_to_first_frame(e_rot, e_root, n_rot[idx], n_root[idx])
            other = [self.masks.parts["lower_body" if halves[i] == "upper" else "upper_body"] for i in idx]
            hard = np.stack([mk.hard for mk in other])[:, None]
            soft = np.stack([mk.soft for mk in other])[:, None]
            alpha = rng.uniform(*self.config.alpha_range, size=k)[:, None, None]
            o_rot, o_root, x_rot, x_root = n_rot.copy(), n_root.copy(), x_rot.copy(), x_root.copy()
            o_rot[idx], o_root[idx] = blend_rotations(n_rot[idx], e_rot, n_root[idx], e_root, hard, soft, alpha)
            x_rot[idx], x_root[idx] = blend_rotations(x_rot[idx], e_rot, x_root[idx], e_root, hard, soft, alpha)
            o_kp = n_kp.copy()
            o_kp[idx] = body_keypoints(self.corpus.skeleton, o_rot[idx], o_root[idx])
        labels = self.corpus.labels
        instr = [self.instructions.style(labels[x].style, labels[x].content, h, rng) for x, h in zip(x_clip, halves)]
        detail = [f"style:{labels[x].style}:{h or 'whole'}" for x, h in zip(x_clip, halves)]
        return _Batch.of("style", (o_rot, o_root, o_kp), (x_rot, x_root), instruction=instr,
                         progress=W.progress(n_clip, n_start), detail=detail,
                         source_id=[labels[i].id for i in n_clip], target_id=[labels[i].id for i in x_clip])

    def _adjust(self, m: int, rng: np.random.Generator, allow_time_warp: bool = True) -> _Batch:
        W = self.windows
        names = [n for n, a in A.ADJUSTMENTS.items()
                 if (allow_time_warp or not a.time_warp) and len(self.adjust_pools[n])]
        chosen = np.array([names[int(i)] for i in rng.integers(len(names), size=m)])
        amount_idx = rng.integers(3, size=m)
        jitter = rng.uniform(0.9, 1.1, size=m)
        parts, order = [], []
        for name in sorted(set(chosen)):
            idx = np.flatnonzero(chosen == name)
            k = len(idx)
            adj = A.ADJUSTMENTS[name]
            strength = np.array(adj.strengths)[amount_idx[idx]] * jitter[idx]
            pool = self.adjust_pools[name]
            if adj.time_warp:
                speed = np.array(adj.strengths)[amount_idx[idx]]  # exact speed factors, no jitter
                need = int(np.ceil(max(speed.max(), 1.0) * (self.length - 1))) + 1
                clips, _ = W.random_windows(pool, k, rng, min_length=need)
                room = self.corpus.lengths[clips] - 1 - np.maximum(speed, 1.0) * (self.length - 1)
                starts = np.floor(rng.random(k) * (np.floor(room) + 1)).astype(np.int64)
                o_rot, o_root, o_kp = W.gather(clips, starts)
                e_rot, e_root = W.gather_fractional(clips, A.time_scale(starts, speed, self.length))
                sides = [None] * k
            else:
                clips, starts, o_rot, o_root, o_kp = self._source_windows(pool, k, rng)
                if adj.sided:  # the hand the content names (lowering a raised hand), else either
                    named = [A.content_side(self.corpus.labels[c].content) for c in clips]
                    coin = rng.random(k) < 0.5
                    side_of = np.array([n or ("left" if h else "right") for n, h in zip(named, coin)])
                    e_rot, e_root = np.empty_like(o_rot), np.empty_like(o_root)
                    for s in ("left", "right"):
                        sel = side_of == s
                        if sel.any():
                            e_rot[sel], e_root[sel] = A.apply(name, self.corpus.skeleton, o_rot[sel], o_root[sel],
                                                              strength[sel], side=s)
                    sides = list(side_of)
                else:
                    e_rot, e_root = A.apply(name, self.corpus.skeleton, o_rot, o_root, strength)
                    sides = [None] * k
            labels = self.corpus.labels
            instr = [self.instructions.adjustment(name, A.AMOUNTS[amount_idx[i]], labels[c].content, s, rng)
                     for i, c, s in zip(idx, clips, sides)]
            detail = [f"adjust:{name}:{s or '-'}:{A.AMOUNTS[amount_idx[i]]}" for i, s in zip(idx, sides)]
            ids = [labels[c].id for c in clips]
            parts.append(_Batch.of("adjust", (o_rot, o_root, o_kp), (e_rot, e_root), instruction=instr,
                                   progress=W.progress(clips, starts), detail=detail, source_id=ids, target_id=ids,
                                   ground_fix=np.full(k, adj.ground_fix)))
            order.append(idx)
        return _Batch.place(parts, order)

    def _temporal(self, m: int, rng: np.random.Generator) -> _Batch:
        base_kinds = ["adjust"] + (["style"] if self.style_keys else []) + (["body_part"] if self.annotated else [])
        chosen = np.array([base_kinds[int(i)] for i in rng.integers(len(base_kinds), size=m)])
        parts, order = [], []
        for kind in sorted(set(chosen)):
            idx = np.flatnonzero(chosen == kind)
            b = self._adjust(len(idx), rng, allow_time_warp=False) if kind == "adjust" else \
                self._style(len(idx), rng) if kind == "style" else self._body_part(len(idx), rng)
            parts.append(b)
            order.append(idx)
        b = _Batch.place(parts, order)
        lo, hi = self.config.temporal_windows
        K = rng.integers(lo, hi + 1, size=m)
        k = np.floor(rng.random(m) * K).astype(np.int64)
        length = WINDOW + STRIDE * (K - 1)
        when = np.array(["start", "middle", "end"])[rng.integers(3, size=m)]
        width = rng.uniform(0.3, 0.55, size=m) * length
        begin = np.where(when == "start", 0.0, np.where(when == "end", length - width, (length - width) / 2))
        end = begin + width
        frames = (STRIDE * k)[:, None] + np.arange(WINDOW)
        weight = span_weights(frames, begin, end, self.config.temporal_ramp)
        rot, root = crossfade(b.orig_rot, b.orig_root, b.edit_rot, b.edit_root, weight)
        instr = [self.instructions.temporal(s, w, rng) for s, w in zip(b.instruction, when)]
        progress = np.array([progress_indicators(int(kk))[int(i)] for kk, i in zip(K, k)])
        detail = [f"temporal:{w}:K{kk}:k{i}|{d}" for w, kk, i, d in zip(when, K, k, b.detail)]
        return _Batch.of("temporal", (b.orig_rot, b.orig_root, b.orig_kp), (rot, root), instruction=instr,
                         progress=progress, detail=detail, source_id=b.source_id, target_id=b.target_id,
                         ground_fix=b.ground_fix, weight=weight)

    # -- public -----------------------------------------------------------------------------
    def sample(self, n: int, rng: np.random.Generator) -> dict:
        """``n`` triplets (see the class docstring). Deterministic for the state of ``rng``."""
        which = rng.choice(len(self.kinds), size=n, p=self.kind_p)
        parts, order = [], []
        gen = {"body_part": self._body_part, "style": self._style, "adjust": self._adjust, "temporal": self._temporal}
        for i, kind in enumerate(self.kinds):
            idx = np.flatnonzero(which == i)
            if len(idx):
                parts.append(gen[kind](len(idx), rng))
                order.append(idx)
        b = _Batch.place(parts, order)
        progress = b.progress.copy()
        if self.config.source_context_prob > 0:
            self._ramp_in_from_source(b, progress, rng)
        edited = body_keypoints(self.corpus.skeleton, b.edit_rot, b.edit_root)
        if b.ground_fix.any():
            g = b.ground_fix
            dy = b.orig_kp[g][..., _FEET, 1].min(-1) - edited[g][..., _FEET, 1].min(-1)
            edited[g, ..., 1] += dy[..., None]
        progress = progress + rng.uniform(-1, 1, size=n) * self.config.progress_jitter
        edited, original = canonicalize_windows(edited), canonicalize_windows(b.orig_kp)
        instruction, detail = list(b.instruction), list(b.detail)
        parts = changed_parts(b.edit_rot, b.orig_rot, edited, original)
        if self.config.mirror_prob > 0:
            mirrored = np.flatnonzero(rng.random(n) < self.config.mirror_prob)
            edited[mirrored], original[mirrored] = mirror_windows(edited[mirrored]), mirror_windows(original[mirrored])
            sides = [list(EDIT_PARTS).index("left_arm"), list(EDIT_PARTS).index("right_arm")]
            parts[np.ix_(mirrored, sides)] = parts[np.ix_(mirrored, sides[::-1])]
            for i in mirrored:
                instruction[i], detail[i] = swap_sides(instruction[i]), swap_sides(detail[i]) + "|mirrored"
        return {
            "edited": edited.astype(np.float32),
            "original": original.astype(np.float32),
            "instruction": instruction,
            "progress": np.clip(progress, 0.0, 0.99).astype(np.float32),
            "kind": b.kind,
            "detail": detail,
            "source_id": b.source_id,
            "target_id": b.target_id,
            "edit_weight": b.weight.astype(np.float32),
            "parts": parts,
        }

    def _ramp_in_from_source(self, b: _Batch, progress: np.ndarray, rng: np.random.Generator) -> None:
        """In place: a ``source_context_prob`` share of the non-temporal triplets of ``b`` keeps the
        original's first ``CONTEXT`` frames and cross-fades the edit in over ``ramp_frames`` frames after
        them (root velocity blended, see :func:`crossfade`); their progress becomes 0, the sampler's first
        window's. Temporal triplets keep their own spans and progress."""
        n = len(progress)
        eligible = np.array([k != "temporal" for k in b.kind])
        chosen = np.flatnonzero(eligible & (rng.random(n) < self.config.source_context_prob))
        if not len(chosen):
            return
        lo, hi = self.config.ramp_frames
        length = rng.integers(lo, hi + 1, size=len(chosen))[:, None]
        ramp = _smoothstep((np.arange(self.length)[None, :] - (CONTEXT - 1)) / length)
        rot, root = crossfade(b.orig_rot[chosen], b.orig_root[chosen], b.edit_rot[chosen], b.edit_root[chosen], ramp)
        b.edit_rot[chosen], b.edit_root[chosen] = rot, root
        b.weight[chosen] = b.weight[chosen] * ramp
        progress[chosen] = 0.0
        for i in chosen:
            b.detail[i] = b.detail[i] + "|source_context"


class CoordinatorSampler:
    """Windows for the body-part coordinator: half natural (label 1, a real corpus window), half
    composited (label 0, BLD of two random windows over a random body part: an arm, both arms,
    upper/lower body or a leg, with a random soft alpha).

    ``sample(n, rng) -> dict(window (n, 16, 28, 3) float32 canonical keypoints, label (n,) float32,
    part list[str] ("natural" or the blended part))``."""

    def __init__(self, corpus: Corpus | None = None, split: str = "train", masks: MaskTable | None = None,
                 alpha_range: tuple[float, float] = (0.3, 0.7)):
        self.corpus = corpus if corpus is not None else Corpus.load(split_ids(split))
        self.masks = masks or MaskTable.load()
        self.windows = _WindowSource(self.corpus)
        self.parts = sorted(self.masks.parts)
        self.alpha_range = alpha_range

    def sample(self, n: int, rng: np.random.Generator) -> dict:
        n_nat = n // 2 + (n % 2) * int(rng.integers(2))
        n_comp = n - n_nat
        W = self.windows
        pool = np.arange(len(self.corpus))
        clips, starts = W.random_windows(pool, n_nat, rng)
        _, _, nat_kp = W.gather(clips, starts)
        s_clip, s_start = W.random_windows(pool, n_comp, rng)
        t_clip, t_start = W.random_windows(pool, n_comp, rng)
        s_rot, s_root, _ = W.gather(s_clip, s_start)
        t_rot, t_root, _ = W.gather(t_clip, t_start)
        t_rot, t_root = align_to_first_frame(t_rot, t_root, s_rot, s_root)
        parts = [self.parts[int(i)] for i in rng.integers(len(self.parts), size=n_comp)]
        hard = np.stack([self.masks.parts[p].hard for p in parts])[:, None] if parts else np.zeros((0, 1, 22), bool)
        soft = np.stack([self.masks.parts[p].soft for p in parts])[:, None] if parts else np.zeros((0, 1, 22), bool)
        alpha = rng.uniform(*self.alpha_range, size=n_comp)[:, None, None]
        c_rot, c_root = blend_rotations(s_rot, t_rot, s_root, t_root, hard, soft, alpha)
        comp_kp = body_keypoints(self.corpus.skeleton, c_rot, c_root)
        window = np.concatenate([nat_kp, comp_kp])
        label = np.concatenate([np.ones(n_nat), np.zeros(n_comp)])
        names = ["natural"] * n_nat + parts
        perm = rng.permutation(n)
        return {"window": canonicalize_windows(window[perm]).astype(np.float32),
                "label": label[perm].astype(np.float32), "part": [names[i] for i in perm]}
