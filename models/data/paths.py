"""Where the training data lives: the shared archives and the ignored unpack cache."""
from __future__ import annotations

import os
import tarfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("MOTIONREFIT_CACHE", REPO / "cache"))


def bandai_archives_dir() -> Path | None:
    """The folder with the Bandai ``*.tar.xz`` archives: ``$MOTIONREFIT_BANDAI`` or ``../shared/data/bandai-namco``."""
    env = os.environ.get("MOTIONREFIT_BANDAI")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data" / "bandai-namco")
    for c in candidates:
        if c.is_dir() and any(c.glob("*.tar.xz")):
            return c
    return None


def ensure_bandai_unpacked(archives: Path | None = None, dest: Path | None = None) -> Path:
    """Unpack every archive once into ``cache/bandai`` (idempotent); returns that folder."""
    archives = archives or bandai_archives_dir()
    if archives is None:
        raise FileNotFoundError(
            "Bandai Namco archives not found: put them in ../shared/data/bandai-namco or set "
            "MOTIONREFIT_BANDAI to a folder holding dataset-*.tar.xz")
    dest = dest or (CACHE / "bandai")
    dest.mkdir(parents=True, exist_ok=True)
    for arc in sorted(archives.glob("*.tar.xz")):
        stamp = dest / f".{arc.name}.unpacked"
        if stamp.exists():
            continue
        with tarfile.open(arc, "r:xz") as tf:
            tf.extractall(dest, filter="data")
        stamp.touch()
    return dest
