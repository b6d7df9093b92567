"""One file holding what training needs: ``python -m models.data pack`` -> ``cache/pack/corpus-v<version>.npz``.

A GPU machine gets the training data as one carried file instead of ``cache/corpus`` (2,700 npz files,
320 MB with the 30 fps arrays). The pack holds, for the train and val splits, at the model rate:

* local body-joint rotations ``(T, 22, 4)`` as 16-bit fixed point (``round(q * 8192)``), stored as per-frame
  differences (wrapping) split into a high and a low byte plane, which deflate packs best: 9.7 MB for the
  115k frames (float32: 36 MB; plain int16 at step 1/32767: 14.4 MB). Keypoints are not stored:
  :class:`Pack` rebuilds them by FK, within 0.54 mm of the prepared corpus's (measured over train + val;
  step 1/32767 gives 0.11 mm for 2.2 MB more, float16 rotations 0.73 mm). Decoding is one wrapping
  cumulative sum, the whole pack is 10.4 MB;
* the root ``(T, 3)`` the same way at 10-micrometre steps (int32, 0.6 MB), clip labels, lengths, the rest
  skeleton and the corpus version;
* the DTW alignment of every style pair the samplers draw (:meth:`TripletSampler.precompute_alignments`,
  keyed by clip ids), so no worker recomputes them;
* optionally (``--text``) the instruction-embedding table gathered so far (``cache/text/instructions-*.npz``,
  float16, about 0.7 kB per sentence: +25 MB for the 35k sentences of the first v2 run), a head start for
  the workers' own caches: 88 % of a fresh batch's instructions are in it, and a worker builds 988 v2
  samples per CPU second instead of 302 (the text encoder costs 3.3 ms per new sentence, a triplet 0.8 ms).

:class:`Pack` gives each split's :class:`~models.data.corpus.Corpus` and alignments; the samplers built
from them draw the same triplets for a seed as those built from ``cache/corpus`` (keypoints to 1 mm).
No other file of ``cache/`` is read.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from motionrefit_addon.core.skeleton import NUM_BODY_JOINTS, Skeleton

from .blend import body_keypoints
from .corpus import CORPUS_DIR, Corpus, load_index
from .labels import ClipLabels
from .paths import CACHE

PACK_FORMAT = "motionrefit-pack-2"
PACK_DIR = CACHE / "pack"
#: quaternion components in steps of 1/8192 (FK keypoints within 0.6 mm; 1/32767 would give 0.11 mm for 2.2 MB more)
QUAT_SCALE = 8192.0
#: root positions in steps of 10 micrometres (int32)
ROOT_SCALE = 1e5
PACK_SPLITS = ("train", "val")


def default_pack_path(corpus_dir: Path | None = None) -> Path:
    """``cache/pack/corpus-v<prepared corpus version>.npz``."""
    return PACK_DIR / f"corpus-v{load_index(corpus_dir)['version']}.npz"


# ----------------------------------------------------------------------------------------------
# fixed-point coding
# ----------------------------------------------------------------------------------------------
def encode_fixed(x: np.ndarray, scale: float, nbytes: int) -> np.ndarray:
    """``(T, ...)`` values -> ``(nbytes, ..., T)`` uint8 byte planes (most significant first) of the wrapping
    differences along time of ``round(x * scale)`` as ``8 * nbytes``-bit integers. Smooth signals give small
    differences, so the high planes are nearly constant and deflate packs them to almost nothing."""
    itype = {2: np.int16, 4: np.int32}[nbytes]
    q = np.round(np.asarray(x, dtype=np.float64) * scale)
    limit = float(np.iinfo(itype).max)
    if np.abs(q).max(initial=0.0) > limit:
        raise ValueError(f"values up to {np.abs(x).max():.4g} do not fit {8 * nbytes}-bit fixed point at scale {scale:g}")
    q = np.moveaxis(q.astype(itype), 0, -1)
    delta = np.diff(q, axis=-1, prepend=np.zeros(q.shape[:-1] + (1,), itype))          # wraps, exactly invertible
    u = np.ascontiguousarray(delta).view(np.uint16 if nbytes == 2 else np.uint32)
    return np.stack([((u >> (8 * k)) & 0xFF).astype(np.uint8) for k in reversed(range(nbytes))])


def decode_fixed(planes: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of :func:`encode_fixed`: ``(T, ...)`` float64."""
    nbytes = len(planes)
    utype, itype = {2: (np.uint16, np.int16), 4: (np.uint32, np.int32)}[nbytes]
    u = np.zeros(planes.shape[1:], utype)
    for k, plane in enumerate(planes):
        u |= plane.astype(utype) << utype(8 * (nbytes - 1 - k))
    q = np.cumsum(u.view(itype), axis=-1, dtype=itype)                                  # wraps back exactly
    return np.moveaxis(q, -1, 0).astype(np.float64) / scale


def encode_rotations(rot: np.ndarray) -> np.ndarray:
    """``(T, J, 4)`` unit quaternions -> 2 byte planes ``(2, J, 4, T)`` at :data:`QUAT_SCALE`."""
    return encode_fixed(rot, QUAT_SCALE, 2)


def decode_rotations(planes: np.ndarray, scale: float = QUAT_SCALE) -> np.ndarray:
    """Inverse of :func:`encode_rotations`: ``(T, J, 4)`` float32 unit quaternions."""
    q = decode_fixed(planes, scale)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------
@dataclass
class PackReport:
    path: Path
    bytes: int
    clips: dict
    frames: dict
    style_pairs: dict
    texts: int
    fk_error_mm: float
    seconds: float

    def summary(self) -> str:
        parts = ", ".join(f"{s} {self.clips[s]} clips / {self.frames[s]} frames / {self.style_pairs[s]} style pairs"
                          for s in self.clips)
        text = f", {self.texts} instruction embeddings" if self.texts else ""
        return (f"wrote {self.path}: {self.bytes / 1e6:.1f} MB ({parts}{text}); keypoints rebuilt by FK within "
                f"{self.fk_error_mm:.3f} mm of the prepared corpus; {self.seconds:.0f} s")


def build_pack(out: Path | str | None = None, *, corpus_dir: Path | None = None,
               splits: dict[str, Iterable[str]] | None = None, text_table: Path | str | None = None,
               log=print) -> PackReport:
    """Write the pack (see the module docstring) from the prepared corpus at ``corpus_dir``.

    ``splits``: clip ids per split (default: ``train`` and ``val`` of ``splits.json``). ``text_table``: an
    ``instructions-*.npz`` of :class:`models.text_cache.InstructionEmbeddings` to include (float16).
    The style-pair alignments are those of the default :class:`TripletConfig` pairing (``seed`` 0,
    ``style_partners`` 3, which model v2 keeps); pairs of another pairing are computed on first use."""
    from .splits import split_ids
    from .triplets import TripletConfig, TripletSampler

    t0 = time.monotonic()
    corpus_dir = Path(corpus_dir or CORPUS_DIR)
    if splits is None:
        splits = {s: split_ids(s) for s in PACK_SPLITS}
    out = Path(out) if out is not None else default_pack_path(corpus_dir)
    arrays: dict[str, np.ndarray] = {}
    report = {"clips": {}, "frames": {}, "style_pairs": {}}
    worst = 0.0
    version = None
    skeleton_offsets = None
    for split, ids in splits.items():
        corpus = Corpus.load(list(ids), corpus_dir)
        version = corpus.version if version is None else version
        if skeleton_offsets is None:
            skeleton_offsets = corpus.skeleton.offsets
        elif not np.array_equal(skeleton_offsets, corpus.skeleton.offsets):
            raise ValueError("the splits of the corpus have different skeletons; re-run `python -m models.data prepare`")
        rot_planes, root_planes = encode_rotations(corpus.rotations), encode_fixed(corpus.root, ROOT_SCALE, 4)
        rebuilt = body_keypoints(corpus.skeleton, decode_rotations(rot_planes),
                                 decode_fixed(root_planes, ROOT_SCALE))
        worst = max(worst, float(np.linalg.norm(rebuilt - corpus.keypoints, axis=-1).max()) * 1e3)
        # the style pairing depends on TripletConfig.seed and style_partners only (defaults); adjustments
        # alone need nothing of the split, so a split without some triplet kind still packs
        sampler = TripletSampler(corpus, split=split, config=TripletConfig(ratios={"adjust": 1.0}))
        sampler.precompute_alignments()
        keys, warps = [], []
        for (ref, other), warp in sorted(sampler._warp_cache.items()):
            keys.append(f"{corpus.ids[ref]}|{corpus.ids[other]}")
            warps.append(np.asarray(warp, np.float64))
        arrays.update({
            f"{split}_labels": np.array(json.dumps([lab.to_dict() for lab in corpus.labels])),
            f"{split}_lengths": corpus.lengths.astype(np.int64),
            f"{split}_rot": rot_planes, f"{split}_root": root_planes,
            f"{split}_align_keys": np.array(keys, dtype=str),
            f"{split}_align_lengths": np.array([len(w) for w in warps], np.int64),
            f"{split}_align": np.concatenate(warps) if warps else np.zeros(0),
        })
        report["clips"][split], report["frames"][split] = len(corpus), int(corpus.lengths.sum())
        report["style_pairs"][split] = len(keys)
        log(f"{split}: {len(corpus)} clips, {int(corpus.lengths.sum())} frames, {len(keys)} style alignments")
    texts = 0
    if text_table is not None:
        with np.load(text_table, allow_pickle=False) as z:
            arrays["text_texts"] = z["texts"]
            vectors = z["vectors"].astype(np.float32)
            # float16: half the size; rows are unit vectors (|x| < 1), so the rounding is at most 2.4e-4
            # absolute (cosine to the encoder's own vector > 0.99999), far inside the encoder's own
            # quantisation (cosine 0.9996 to the float32 MiniLM, see the model card)
            arrays["text_vectors"] = vectors.astype(np.float16)
            arrays["text_table"] = np.array(Path(text_table).name)
            texts = len(z["texts"])
    meta = {"format": PACK_FORMAT, "corpus_version": version, "splits": list(splits),
            "quat_scale": QUAT_SCALE, "root_scale": ROOT_SCALE, "fk_error_mm": worst}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), skeleton_offsets=skeleton_offsets, **arrays)
    os.replace(tmp, out)
    return PackReport(out, out.stat().st_size, report["clips"], report["frames"], report["style_pairs"], texts,
                      worst, time.monotonic() - t0)


# ----------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------
class Pack:
    """A loaded pack: :meth:`corpus`, :meth:`alignments` per split, and the optional text table."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no corpus pack at {self.path}: build it with `python -m models.data pack` "
                                    "(from a prepared cache/corpus)")
        with np.load(self.path, allow_pickle=False) as z:
            self._z = {k: z[k] for k in z.files}
        self.meta = json.loads(str(self._z["meta"]))
        if self.meta.get("format") != PACK_FORMAT:
            raise ValueError(f"{self.path} is not a corpus pack of format {PACK_FORMAT!r} "
                             f"(found {self.meta.get('format')!r}); rebuild it with `python -m models.data pack`")
        self.version = self.meta["corpus_version"]
        self.skeleton = Skeleton(self._z["skeleton_offsets"], name="corpus")
        self._corpora: dict[str, Corpus] = {}

    @property
    def splits(self) -> list[str]:
        return list(self.meta["splits"])

    def _check_split(self, split: str) -> None:
        if split not in self.splits:
            raise KeyError(f"split {split!r} is not in the pack {self.path} (it holds {self.splits})")

    def corpus(self, split: str) -> Corpus:
        """The split's :class:`Corpus` (keypoints rebuilt by FK from the stored rotations and root)."""
        self._check_split(split)
        if split not in self._corpora:
            z = self._z
            labels = [ClipLabels.from_dict(d) for d in json.loads(str(z[f"{split}_labels"]))]
            lengths = z[f"{split}_lengths"].astype(np.int64)
            rot = decode_rotations(z[f"{split}_rot"], float(self.meta["quat_scale"]))
            root = decode_fixed(z[f"{split}_root"], float(self.meta["root_scale"])).astype(np.float32)
            if rot.shape[1] != NUM_BODY_JOINTS or len(rot) != int(lengths.sum()) or len(root) != len(rot):
                raise ValueError(f"{self.path}: split {split!r} is inconsistent (rotations {rot.shape}, root "
                                 f"{root.shape}, {int(lengths.sum())} frames by the lengths); rebuild the pack")
            kp = body_keypoints(self.skeleton, rot, root).astype(np.float32)
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
            corpus = Corpus(labels, starts, lengths, rot, root, kp, self.skeleton, version=self.version)
            self._corpora[split] = corpus
        return self._corpora[split]

    def alignments(self, split: str) -> dict[str, np.ndarray]:
        """``{"<reference id>|<other id>": warp}`` (the format of ``precompute_alignments``' cache file)."""
        self._check_split(split)
        z = self._z
        ends = np.cumsum(z[f"{split}_align_lengths"])
        values = z[f"{split}_align"]
        return {k: values[e - n:e] for k, n, e in zip(z[f"{split}_align_keys"].tolist(),
                                                      z[f"{split}_align_lengths"].tolist(), ends.tolist())}

    def text_table(self) -> tuple[list[str], np.ndarray] | None:
        """``(texts, (N, 384) float32 vectors)`` when the pack holds an embedding table, else ``None``."""
        if "text_texts" not in self._z:
            return None
        return self._z["text_texts"].tolist(), self._z["text_vectors"].astype(np.float32)

    def triplet_sampler(self, split: str, config=None):
        """A :class:`TripletSampler` over the split, with the pack's alignments in place."""
        from .triplets import TripletSampler
        sampler = TripletSampler(self.corpus(split), split=split, config=config)
        sampler.use_alignments(self.alignments(split))
        return sampler


def load_pack(path: Path | str) -> Pack:
    return Pack(path)
