"""The retargeted training corpus: ``prepare`` (BVH -> per-clip npz cache) and the in-memory
:class:`Corpus` the samplers draw windows from.

Per clip, ``cache/corpus/<id>.npz`` holds (float32 unless noted):

* ``rotations_30`` ``(F30, 55, 4)`` local wxyz quaternions at 30 fps, ``root_30`` ``(F30, 3)``
  pelvis world position (metres, Y-up), ``keypoints_30`` ``(F30, 28, 3)``;
* the same at the model rate (``MODEL_FPS`` = 10): ``rotations_10``, ``root_10``, ``keypoints_10``
  (rotations slerp-resampled, keypoints = FK of the resampled pose);
* ``skeleton_offsets`` ``(55, 3)`` float64, ``labels`` (JSON: id, dataset, content, style, take,
  source), and the cache key ``source_size``, ``source_mtime_ns``, ``code_version``.

Every clip is retargeted onto the project's neutral skeleton (whose bone lengths *are* the
Bandai skeleton's), so one skeleton serves the whole corpus and batched FK needs no per-clip
offsets.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from motionrefit_addon.core.axes import MODEL_FPS
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fk import keypoints as fk_keypoints
from motionrefit_addon.core.resample import resample_clip
from motionrefit_addon.core.skeleton import NUM_BODY_JOINTS, Skeleton, neutral_skeleton
from motionrefit_addon.core.windows import WINDOW

from .labels import ClipLabels, parse_stem
from .paths import CACHE, ensure_bandai_unpacked

CORPUS_FORMAT = 1
SOURCE_FPS = 30.0
CORPUS_DIR = CACHE / "corpus"
INDEX_NAME = "index.json"
_REPO = Path(__file__).resolve().parents[2]
#: Source files whose changes invalidate the cache (the retargeting, resampling and FK code),
#: relative to the repo. Changes to the npz layout bump ``CORPUS_FORMAT`` instead.
_RETARGET_SOURCES = ("motionrefit_addon/io/bandai.py", "motionrefit_addon/io/bvh.py",
                     "motionrefit_addon/core/fit.py", "motionrefit_addon/core/resample.py",
                     "motionrefit_addon/core/fk.py", "motionrefit_addon/core/skeleton.py")


def code_version() -> str:
    """``"<format>-<sha1 of the retargeting sources>"``: part of every clip's cache key."""
    h = hashlib.sha1()
    for rel in _RETARGET_SOURCES:
        p = _REPO / rel
        h.update(rel.encode())
        h.update(p.read_bytes() if p.exists() else b"<missing>")
    return f"{CORPUS_FORMAT}-{h.hexdigest()[:12]}"


def bandai_files(bandai_dir: Path) -> list[Path]:
    """All ``dataset-*/data/*.bvh`` under an unpacked Bandai folder, sorted by name."""
    return sorted(Path(bandai_dir).glob("dataset-*/data/*.bvh"), key=lambda p: p.name)


def default_loader(path: Path) -> Clip:
    """Retarget one Bandai BVH onto the neutral SMPL-X skeleton (30 fps)."""
    try:
        from motionrefit_addon.io.bandai import load_bandai_clip
    except ImportError as exc:  # pragma: no cover - depends on the fit engineer's module
        raise ImportError("motionrefit_addon.io.bandai.load_bandai_clip is needed to prepare the corpus "
                          f"({exc}); it is part of the BVH/retargeting work (io/bandai.py)") from exc
    return load_bandai_clip(path, skeleton=neutral_skeleton())


def clip_arrays(clip: Clip) -> dict[str, np.ndarray]:
    """The stored arrays of one clip (see module docstring) from a clip at any frame rate."""
    c30 = resample_clip(clip, SOURCE_FPS)
    c10 = resample_clip(clip, MODEL_FPS)
    return {
        "rotations_30": c30.rotations.astype(np.float32), "root_30": c30.root_positions.astype(np.float32),
        "keypoints_30": fk_keypoints(c30).astype(np.float32),
        "rotations_10": c10.rotations.astype(np.float32), "root_10": c10.root_positions.astype(np.float32),
        "keypoints_10": fk_keypoints(c10).astype(np.float32),
        "skeleton_offsets": np.asarray(clip.skeleton.offsets, dtype=np.float64),
    }


def _source_key(path: Path) -> tuple[int, int]:
    st = path.stat()
    return int(st.st_size), int(st.st_mtime_ns)


def _is_up_to_date(npz_path: Path, size: int, mtime: int, version: str) -> bool:
    if not npz_path.exists():
        return False
    try:
        with np.load(npz_path) as z:
            return (int(z["source_size"]) == size and int(z["source_mtime_ns"]) == mtime
                    and str(z["code_version"]) == version)
    except Exception:  # a truncated or foreign file is simply rebuilt
        return False


def _prepare_one(job: tuple) -> dict:
    """Worker: retarget one BVH and write its npz. Returns an index entry."""
    path, root, out_dir, version, loader = job
    path = Path(path)
    labels = parse_stem(path.stem, str(path.relative_to(root)))
    size, mtime = _source_key(path)
    entry = {"labels": labels.to_dict(), "source_size": size, "source_mtime_ns": mtime}
    npz_path = Path(out_dir) / f"{labels.id}.npz"
    if _is_up_to_date(npz_path, size, mtime, version):
        with np.load(npz_path) as z:
            entry.update(status="ok", cached=True, frames_30=int(z["root_30"].shape[0]),
                         frames_10=int(z["root_10"].shape[0]))
        return entry
    try:
        clip = (loader or default_loader)(path)
        arrays = clip_arrays(clip)
    except ImportError:
        raise
    except Exception as exc:  # reported, not fatal: one bad file must not stop the corpus
        entry.update(status="skipped", reason=f"load error: {type(exc).__name__}: {exc}")
        return entry
    frames_10 = arrays["root_10"].shape[0]
    entry.update(frames_30=int(arrays["root_30"].shape[0]), frames_10=int(frames_10))
    if frames_10 < WINDOW:
        entry.update(status="skipped", reason=f"too short: {frames_10} frames at {MODEL_FPS:g} fps < {WINDOW}")
        if npz_path.exists():
            npz_path.unlink()
        return entry
    tmp = npz_path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, labels=json.dumps(labels.to_dict()), source_size=size, source_mtime_ns=mtime,
                        code_version=version, **arrays)
    os.replace(tmp, npz_path)
    entry.update(status="ok", cached=False)
    return entry


@dataclass
class PrepareReport:
    """What ``prepare`` did: index entries per clip id, and the counts."""

    entries: dict[str, dict]
    version: str

    @property
    def ok(self) -> list[str]:
        return sorted(k for k, e in self.entries.items() if e["status"] == "ok")

    @property
    def skipped(self) -> dict[str, str]:
        return {k: e["reason"] for k, e in sorted(self.entries.items()) if e["status"] == "skipped"}

    @property
    def rebuilt(self) -> list[str]:
        return sorted(k for k, e in self.entries.items() if e["status"] == "ok" and not e.get("cached"))

    def summary(self) -> str:
        lines = [f"corpus {self.version}: {len(self.ok)} clips ready ({len(self.rebuilt)} rebuilt, "
                 f"{len(self.ok) - len(self.rebuilt)} up to date), {len(self.skipped)} skipped"]
        lines += [f"  skipped {k}: {why}" for k, why in self.skipped.items()]
        return "\n".join(lines)


def prepare(bandai_dir: Path | None = None, out_dir: Path | None = None, *, processes: int = 2,
            loader: Callable[[Path], Clip] | None = None, files: Sequence[Path] | None = None,
            progress: bool = True) -> PrepareReport:
    """Retarget every Bandai clip into ``out_dir`` (default ``cache/corpus``), incrementally.

    * ``bandai_dir``: an unpacked Bandai folder (default: unpack the shared archives once).
    * ``files``: restrict to these BVH files (tests use a handful).
    * ``processes``: worker processes (2 by default; 1 runs in-process).
    * ``loader``: ``path -> Clip`` (default :func:`default_loader`, the project's Bandai retargeting).

    A clip is rebuilt only if its source size, mtime or :func:`code_version` changed. Clips shorter
    than one window at the model rate are skipped and reported. Writes ``index.json``."""
    root = Path(bandai_dir) if bandai_dir else ensure_bandai_unpacked()
    out = Path(out_dir) if out_dir else CORPUS_DIR
    out.mkdir(parents=True, exist_ok=True)
    paths = list(files) if files is not None else bandai_files(root)
    if not paths:
        raise FileNotFoundError(f"no dataset-*/data/*.bvh under {root}: is it an unpacked Bandai folder?")
    version = code_version()
    jobs = [(str(p), str(root), str(out), version, loader) for p in paths]
    bar = _progress_bar(len(jobs), progress)
    entries: dict[str, dict] = {}
    if processes <= 1:
        results: Iterable[dict] = map(_prepare_one, jobs)
        for e in results:
            entries[e["labels"]["id"]] = e
            bar.update(1)
    else:
        with get_context("spawn").Pool(processes) as pool:
            for e in pool.imap_unordered(_prepare_one, jobs, chunksize=4):
                entries[e["labels"]["id"]] = e
                bar.update(1)
    bar.close()
    report = PrepareReport(dict(sorted(entries.items())), version)
    index_path = out / INDEX_NAME
    old = json.loads(index_path.read_text()) if index_path.exists() else {}
    merged = dict(old.get("clips", {})) if files is not None else {}
    merged.update(report.entries)
    index_path.write_text(json.dumps({"version": version, "clips": dict(sorted(merged.items()))}, indent=1))
    return report


def _progress_bar(total: int, enabled: bool):
    try:
        from tqdm import tqdm
        return tqdm(total=total, desc="retarget", unit="clip", disable=not enabled)
    except ImportError:  # pragma: no cover
        class _Null:
            def update(self, n): pass
            def close(self): pass
        return _Null()


def load_index(corpus_dir: Path | None = None) -> dict:
    """``index.json`` of a prepared corpus; a clear error if ``prepare`` has not run."""
    p = Path(corpus_dir or CORPUS_DIR) / INDEX_NAME
    if not p.exists():
        raise FileNotFoundError(f"no prepared corpus at {p.parent}: run `python -m models.data prepare` first")
    return json.loads(p.read_text())


# --------------------------------------------------------------------------------------
# In-memory corpus at the model rate
# --------------------------------------------------------------------------------------
@dataclass
class Corpus:
    """Model-rate clips concatenated for fast window gathering.

    * ``labels``: one :class:`ClipLabels` per clip; ``starts``/``lengths`` ``(N,)`` int64 frame
      ranges into the concatenated arrays;
    * ``rotations`` ``(T, 22, 4)`` float32 local body-joint quaternions (the only joints the 28
      keypoints depend on), ``root`` ``(T, 3)`` float32 pelvis positions, ``keypoints`` ``(T, 28, 3)``
      float32 (metres, Y-up, world), all at ``MODEL_FPS``;
    * ``skeleton``: the one rest skeleton of every clip; ``version``: the prepared cache's version.
    """

    labels: list[ClipLabels]
    starts: np.ndarray
    lengths: np.ndarray
    rotations: np.ndarray
    root: np.ndarray
    keypoints: np.ndarray
    skeleton: Skeleton
    version: str = "in-memory"  # the prepared corpus' code version (cache keys derived from it)
    _by_id: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._by_id = {lab.id: i for i, lab in enumerate(self.labels)}

    def __len__(self) -> int:
        return len(self.labels)

    def index(self, clip_id: str) -> int:
        return self._by_id[clip_id]

    @property
    def ids(self) -> list[str]:
        return [lab.id for lab in self.labels]

    def clip_slice(self, i: int) -> slice:
        return slice(int(self.starts[i]), int(self.starts[i] + self.lengths[i]))

    def select(self, predicate: Callable[[ClipLabels], bool]) -> np.ndarray:
        """Indices of the clips whose labels satisfy ``predicate``."""
        return np.array([i for i, lab in enumerate(self.labels) if predicate(lab)], dtype=np.int64)

    @classmethod
    def from_arrays(cls, items: Sequence[tuple[ClipLabels, np.ndarray, np.ndarray, np.ndarray]],
                    skeleton: Skeleton) -> "Corpus":
        """From ``(labels, rotations (F,>=22,4), root (F,3), keypoints (F,28,3))`` model-rate clips."""
        if not items:
            raise ValueError("an empty corpus: no clips were given (check the split and the prepared cache)")
        lengths = np.array([len(it[2]) for it in items], dtype=np.int64)
        if lengths.min() < WINDOW:
            bad = [it[0].id for it in items if len(it[2]) < WINDOW]
            raise ValueError(f"clips shorter than {WINDOW} model-rate frames: {bad[:5]}")
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        rot = np.concatenate([np.asarray(it[1])[:, :NUM_BODY_JOINTS] for it in items]).astype(np.float32)
        root = np.concatenate([it[2] for it in items]).astype(np.float32)
        kp = np.concatenate([it[3] for it in items]).astype(np.float32)
        return cls([it[0] for it in items], starts, lengths, rot, root, kp, skeleton)

    @classmethod
    def from_clips(cls, clips: Sequence[tuple[ClipLabels, Clip]]) -> "Corpus":
        """From clips at any frame rate (resampled to ``MODEL_FPS``); they must share one skeleton."""
        skel = clips[0][1].skeleton
        items = []
        for lab, clip in clips:
            if clip.skeleton != skel:
                raise ValueError(f"clip {lab.id} has a different skeleton: a corpus has one skeleton")
            a = clip_arrays(clip)
            items.append((lab, a["rotations_10"], a["root_10"], a["keypoints_10"]))
        return cls.from_arrays(items, skel)

    @classmethod
    def load(cls, ids: Iterable[str] | None = None, corpus_dir: Path | None = None) -> "Corpus":
        """Load prepared clips (all ready clips of the index, or ``ids``) from the npz cache.

        Ids that ``prepare`` skipped (e.g. too short) are left out; ids it never saw raise."""
        d = Path(corpus_dir or CORPUS_DIR)
        index = load_index(d)
        ready = {k for k, e in index["clips"].items() if e["status"] == "ok"}
        wanted = sorted(ready) if ids is None else [i for i in ids if i in ready or i not in index["clips"]]
        missing = [i for i in wanted if i not in ready]
        if missing:
            raise KeyError(f"{len(missing)} clips not in the prepared corpus at {d} (e.g. {missing[:3]}): "
                           "run `python -m models.data prepare`")
        items, skel = [], None
        for cid in wanted:
            with np.load(d / f"{cid}.npz") as z:
                offsets = z["skeleton_offsets"]
                if skel is None:
                    skel = Skeleton(offsets, name="corpus")
                elif not np.array_equal(offsets, skel.offsets):
                    raise ValueError(f"clip {cid} has a different skeleton from the rest of the corpus; "
                                     "re-run `python -m models.data prepare`")
                lab = ClipLabels.from_dict(json.loads(str(z["labels"])))
                items.append((lab, z["rotations_10"], z["root_10"], z["keypoints_10"]))
        corpus = cls.from_arrays(items, skel)
        corpus.version = index["version"]
        return corpus
