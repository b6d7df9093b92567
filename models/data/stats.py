"""Corpus tables (``stats``) and the mask motion-energy report (``check-masks``)."""
from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from motionrefit_addon.core.axes import MODEL_FPS
from motionrefit_addon.core.skeleton import BODY_PARTS, JOINT_NAMES

from .corpus import SOURCE_FPS, Corpus, load_index
from .labels import ClipLabels
from .masks import MaskTable, check_clip, joint_energy
from .splits import SPLITS, load_splits


def _split_of(splits: dict[str, list[str]]) -> dict[str, str]:
    return {cid: s for s, ids in splits.items() for cid in ids}


def corpus_rows(corpus_dir: Path | None = None, splits_path: Path | None = None):
    """``(group, key) -> split -> [clips, frames at 30 fps]`` over the prepared clips, for groups
    "content" and "style" (keys ``dataset/content`` and ``dataset/style``) and "total"."""
    index = load_index(corpus_dir)
    split_of = _split_of(load_splits(splits_path))
    rows: dict[tuple[str, str], dict[str, list[int]]] = defaultdict(lambda: {s: [0, 0] for s in SPLITS})
    for cid, e in index["clips"].items():
        if e["status"] != "ok":
            continue
        lab = ClipLabels.from_dict(e["labels"])
        split = split_of.get(cid)
        if split is None:
            raise KeyError(f"clip {cid} is in the corpus but in no split: run `python -m models.data splits`")
        for key in (("content", f"{lab.dataset}/{lab.content}"), ("style", f"{lab.dataset}/{lab.style}"),
                    ("total", "all")):
            rows[key][split][0] += 1
            rows[key][split][1] += int(e["frames_30"])
    return rows


def corpus_table(markdown: bool = False, corpus_dir: Path | None = None, splits_path: Path | None = None) -> str:
    """The per-content and per-style table: clips, hours, frames (30 fps), per split."""
    rows = corpus_rows(corpus_dir, splits_path)
    index = load_index(corpus_dir)
    skipped = {k: e.get("reason", "") for k, e in index["clips"].items() if e["status"] != "ok"}
    head = ["group", "clips train/val/test", "hours train/val/test", "frames@30fps train/val/test"]
    lines = []
    for group in ("content", "style", "total"):
        for (g, key) in sorted(k for k in rows if k[0] == group):
            r = rows[(g, key)]
            clips = "/".join(str(r[s][0]) for s in SPLITS)
            hours = "/".join(f"{r[s][1] / SOURCE_FPS / 3600:.3f}" for s in SPLITS)
            frames = "/".join(str(r[s][1]) for s in SPLITS)
            lines.append([f"{g}: {key}", clips, hours, frames])
    if markdown:
        out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        out += ["| " + " | ".join(row) + " |" for row in lines]
    else:
        widths = [max(len(r[i]) for r in lines + [head]) for i in range(len(head))]
        out = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
        out += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in lines]
    out.append(f"\nskipped clips: {len(skipped)} (`python -m models.data prepare` lists each one)")
    groups = Counter((k.rsplit("_", 1)[0], why.split(":")[0]) for k, why in skipped.items())
    out += [f"  {cell}: {n} {why}" for (cell, why), n in sorted(groups.items())]
    return "\n".join(out)


_GROUPS = {name: [j for j in joints] for name, joints in BODY_PARTS.items()}


def content_energy_profile(corpus: Corpus) -> dict[str, dict[str, float]]:
    """Per content, the share of joint rotation energy in each BODY_PARTS group (left/right arm and
    leg, torso): which side a gesture or a kick uses."""
    sums: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(len(JOINT_NAMES[:22])))
    for i, lab in enumerate(corpus.labels):
        e = joint_energy(corpus.rotations[corpus.clip_slice(i)], MODEL_FPS)
        e[0] = 0.0
        sums[lab.content] += e / max(e.sum(), 1e-12)
    return {c: {g: float(s[j].sum() / s.sum()) for g, j in _GROUPS.items()} for c, s in sorted(sums.items())}


def check_masks_report(verbose: bool = False, corpus: Corpus | None = None, masks: MaskTable | None = None):
    """Run the motion-energy check on every clip of an annotated content. Returns
    ``(report text, flagged checks)``."""
    corpus = corpus if corpus is not None else Corpus.load()
    masks = masks or MaskTable.load()
    checks = []
    for i, lab in enumerate(corpus.labels):
        mask = masks.for_content(lab.content)
        if mask is not None:
            checks.append(check_clip(lab.id, lab.content, mask, corpus.rotations[corpus.clip_slice(i)], MODEL_FPS))
    by_content = defaultdict(list)
    for c in checks:
        by_content[c.content].append(c)
    lines = ["content               part        clips  flagged  energy in mask (uniform share)  most moving joints"]
    for content, cs in sorted(by_content.items()):
        flagged = [c for c in cs if c.flagged]
        tops = Counter(t for c in cs for t in c.top_joints[:1]).most_common(3)
        share = np.mean([c.in_mask_share for c in cs])
        lines.append(f"{content:21s} {cs[0].part:11s} {len(cs):5d}  {len(flagged):7d}  {share:14.0%} ({cs[0].expected_share:.0%})"
                     f"            " + ", ".join(f"{n} x{k}" for n, k in tops))
    lines.append("")
    lines.append("energy share per body group (mean over clips):")
    for content, prof in content_energy_profile(corpus).items():
        lines.append(f"  {content:21s} " + "  ".join(f"{g} {v:.0%}" for g, v in prof.items()))
    flagged = [c for c in checks if c.flagged]
    lines.append("")
    lines.append(f"flagged {len(flagged)} of {len(checks)} annotated clips")
    for c in (flagged if verbose else flagged[:25]):
        lines.append(f"  {c.clip_id}: {c.reason} (top: {', '.join(c.top_joints)})")
    if not verbose and len(flagged) > 25:
        lines.append(f"  ... {len(flagged) - 25} more (--verbose)")
    return "\n".join(lines), flagged
