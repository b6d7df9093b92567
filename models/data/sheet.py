"""Stick-figure sheet of sampled triplets (``python -m models.data sheet``).

Each triplet gets a front view (x right = body's left, y up) and a side view (z forward, y up) of
its canonical windows: the original in blue, the edited window in red, frames 0, 7 and 15 drawn
with increasing opacity. The title is the instruction and the sampler's detail string.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from motionrefit_addon.core.skeleton import KEYPOINT_PARENTS

from .corpus import Corpus
from .splits import split_ids
from .triplets import TripletConfig, TripletSampler

FRAMES = (0, 7, 15)


def _draw(ax, kp: np.ndarray, h: int, color: str) -> None:
    for n, f in enumerate(FRAMES):
        alpha = 0.25 + 0.75 * n / (len(FRAMES) - 1)
        p = kp[f]
        for j, parent in enumerate(KEYPOINT_PARENTS):
            if parent >= 0:
                ax.plot([p[j, h], p[parent, h]], [p[j, 1], p[parent, 1]], color=color, alpha=alpha, lw=1.6)


def draw_sheet(out: Path, seed: int = 3, corpus: Corpus | None = None, per_kind: int = 2) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    corpus = corpus if corpus is not None else Corpus.load(split_ids("train"))
    kinds = ("body_part", "style", "adjust", "temporal")
    rows = []
    for i, kind in enumerate(kinds):
        s = TripletSampler(corpus, split="train", config=TripletConfig(ratios={kind: 1.0}))
        b = s.sample(per_kind, np.random.default_rng([seed, i]))
        rows += [{k: (v[j] if not isinstance(v, np.ndarray) else v[j]) for k, v in b.items()} for j in range(per_kind)]
    cols = 2  # triplets per figure row
    nrows = int(np.ceil(len(rows) / cols))
    fig, axes = plt.subplots(nrows, 2 * cols, figsize=(16, 4.2 * nrows), squeeze=False)
    for t, trip in enumerate(rows):
        r, c = divmod(t, cols)
        for v, (h, name) in enumerate(((0, "front (x: body left)"), (2, "side (z: forward)"))):
            ax = axes[r, 2 * c + v]
            _draw(ax, trip["original"], h, "tab:blue")
            _draw(ax, trip["edited"], h, "tab:red")
            ax.set_aspect("equal")
            ax.set_xlabel(name, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if v == 0:
                title = f"[{trip['kind']}] {trip['instruction']}\n{trip['detail']}  (progress {trip['progress']:.2f})"
                ax.set_title("\n".join(textwrap.wrap(title, 70)), fontsize=9, loc="left")
    for t in range(len(rows), nrows * cols):
        r, c = divmod(t, cols)
        axes[r, 2 * c].axis("off")
        axes[r, 2 * c + 1].axis("off")
    fig.suptitle("Training triplets: original (blue) vs edited (red), canonical windows, frames 0/7/15 "
                 "(faint to solid), metres", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
