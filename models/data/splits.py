"""Train/val/test splits by take, stratified over (dataset, content, style).

Every Bandai file is one take, so a take is in exactly one split. Rules (fixed seed):

* **dataset-2** (17-104 takes per cell): each cell is shuffled and cut 80/10/10, with at least one
  take in val and one in test.
* **dataset-1** has one take per cell except ``walk`` (two per style). Its single-take cells all go
  to **train**: holding one out would remove that content x style combination (and, for most
  gestures, the only take of the content) from training, and dataset-1's styles are its main
  value. Its second walk takes (``walk_*_002``, all 15 styles) form a **test** group, so the
  evaluation has dataset-1 style pairs (normal -> X) on unseen takes. Dataset-1 contributes
  nothing to val.
"""
from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .labels import ClipLabels

SPLITS = ("train", "val", "test")
SPLITS_PATH = Path(__file__).resolve().parent / "splits.json"
SEED = 20250326


def make_splits(labels: Iterable[ClipLabels], seed: int = SEED, val: float = 0.1, test: float = 0.1) -> dict[str, list[str]]:
    """Assign every clip id to train/val/test (see module docstring). Deterministic for a seed."""
    cells: dict[tuple, list[ClipLabels]] = defaultdict(list)
    for lab in labels:
        cells[lab.cell].append(lab)
    out = {s: [] for s in SPLITS}
    for cell in sorted(cells):
        takes = sorted(cells[cell], key=lambda lab: lab.take)
        dataset, content, _style = cell
        if dataset == "dataset-1":
            for lab in takes:
                out["test" if (content == "walk" and lab.take == "002") else "train"].append(lab.id)
            continue
        rng = np.random.default_rng([seed, *map(ord, "|".join(cell))])
        order = [takes[i] for i in rng.permutation(len(takes))]
        n = len(order)
        n_val = max(1, int(round(n * val))) if n >= 3 else 0
        n_test = max(1, int(round(n * test))) if n >= 3 else 0
        for i, lab in enumerate(order):
            split = "val" if i < n_val else "test" if i < n_val + n_test else "train"
            out[split].append(lab.id)
    return {s: sorted(v) for s, v in out.items()}


def save_splits(splits: dict[str, list[str]], path: Path = SPLITS_PATH, seed: int = SEED) -> None:
    path.write_text(json.dumps({"about": __doc__.strip().splitlines()[0], "seed": seed,
                                **{s: splits[s] for s in SPLITS}}, indent=0) + "\n")


def load_splits(path: Path | None = None) -> dict[str, list[str]]:
    p = Path(path or SPLITS_PATH)
    if not p.exists():
        raise FileNotFoundError(f"{p} is missing: run `python -m models.data splits`")
    data = json.loads(p.read_text())
    return {s: list(data[s]) for s in SPLITS}


def split_ids(split: str, path: Path | None = None) -> list[str]:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: expected one of {SPLITS}")
    return load_splits(path)[split]
