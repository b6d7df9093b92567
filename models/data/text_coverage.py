"""How well the training phrasings cover held-out wording, as the text encoder sees it.

The model reads an instruction only through the frozen sentence embedding (``motionrefit_addon.core.text``,
MiniLM). If the training instruction nearest to a new phrasing (cosine) asks for something else, the model
has little chance of doing what the new phrasing says. :func:`text_coverage` measures that: it draws
training instructions from the ``train`` sampler (train phrasings) and held-out ones from a ``val``/``test``
sampler (held-out phrasings only), embeds both with the shipped encoder and reports, per edit kind, the
share of held-out instructions whose nearest training instruction has the right

* **content**: the target content (body part), the style (style; dataset-1/-2 names of one style count as
  one: masculinity = masculine, old = elderly, tired = exhausted) or the adjustment (adjust);
* **part**: the body part of the edit (body part), the half or ``whole`` (style);
* **side**: left / right, over the held-out cases that have one (a sided content, part or adjustment);
* **amount** (adjust): small / medium / large.

When the training config mirrors triplets (model v2: half of them, "left" and "right" swapped in the text),
the training draw is closed under that mirror: each drawn instruction is kept with its mirror image too, as
training (millions of draws) sees every sentence on both sides; a finite draw would otherwise hold many
sentences on one side only and count the missing twin against the other side.

A nearest training sentence that several samples share with different labels (``"dance"`` for two dance
contents) counts as right when any of them is.

The nearest single sentence depends on how many training sentences are drawn (more of them bring more
near-misses: a wrong-side sentence of the same template is often closer than the right-side one of another), so
the report also gives a measure that settles as the draw grows: the **nearest centroid**, where each label's
centroid is the mean embedding of the training instructions that have it (frequency-weighted, as training sees
them) and a held-out instruction gets the label of its nearest centroid; and a **linear probe** (a ridge
classifier on the training embeddings, one-hot targets), the best a linear read-out of the pooled embedding
(what the denoiser's text projection is) can do with these training phrasings. ``python -m models.data text-coverage`` prints the table
(``--instructions`` measures another phrasing file, e.g. an earlier revision, on the same draws).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .instructions import Instructions

KINDS = ("body_part", "style", "adjust")
FIELDS = ("content", "part", "side", "amount")
#: dataset-1 and dataset-2 names of one style (they share their phrasings)
STYLE_ALIASES = {"masculinity": "masculine", "old": "elderly", "tired": "exhausted"}
V2_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "v2.json"
EmbedFn = Callable[[Sequence[str]], np.ndarray]


def _side_of(*names: str) -> str:
    for name in names:
        words = name.replace("_", "-").split("-")
        for side in ("left", "right", "both"):
            if side in words:
                return side
    return "-"


def labels_of(detail: str) -> dict:
    """What a sampler ``detail`` string says the instruction asks for: ``{kind, content, part, side, amount}``
    (``"-"`` where it does not apply). Temporal wrappers and the ``|mirrored`` / ``|source_context`` tags
    are skipped: the label is the edit's own."""
    pieces = [p for p in detail.split("|") if p not in ("mirrored", "source_context") and not p.startswith("temporal:")]
    if len(pieces) != 1:
        raise ValueError(f"cannot read sampler detail {detail!r}")
    f = pieces[0].split(":")
    if f[0] == "body_part" and len(f) == 3:
        return {"kind": "body_part", "content": f[1], "part": f[2], "side": _side_of(f[1], f[2]), "amount": "-"}
    if f[0] == "pair" and len(f) == 3:  # fixed_pairs_only: "pair:<source>-><target>:<style>"
        target = f[1].split("->")[1]
        return {"kind": "body_part", "content": target, "part": "-", "side": _side_of(target), "amount": "-"}
    if f[0] == "style" and len(f) == 3:
        return {"kind": "style", "content": STYLE_ALIASES.get(f[1], f[1]), "part": f[2], "side": "-", "amount": "-"}
    if f[0] == "adjust" and len(f) == 4:
        side = f[2] if f[2] in ("left", "right") else _side_of(f[1])
        return {"kind": "adjust", "content": f[1], "part": "-", "side": side, "amount": f[3]}
    raise ValueError(f"cannot read sampler detail {detail!r}")


@dataclass
class Coverage:
    """Nearest-training-instruction agreement for one edit kind."""

    kind: str
    heldout: int                 # held-out instructions measured
    train_sentences: int         # distinct training sentences searched
    exact: int                   # held-out instructions that are also training sentences (should be 0)
    right: dict                  # field -> share in [0, 1] (None where no held-out case has the field)
    centroid: dict               # field -> share in [0, 1] by the nearest label centroid
    probe: dict                  # field -> share in [0, 1] by the linear probe
    cases: dict                  # field -> number of held-out cases the share is over
    misses: list                 # (held-out text, nearest training text, field) examples, for inspection

    MEASURES = ("nearest", "centroid", "probe")

    def rows(self) -> list[list[str]]:
        """One table row per measure: kind, measure, held-out, train sentences, then a share per field."""
        out = []
        for m in self.MEASURES:
            shares = getattr(self, "right" if m == "nearest" else m)
            out.append([self.kind, m, str(self.heldout), str(self.train_sentences)]
                       + ["-" if shares[f] is None else f"{100 * shares[f]:.1f}" for f in FIELDS])
        return out


def nearest_coverage(kind: str, train_texts: Sequence[str], train_labels: Sequence[dict],
                     held_texts: Sequence[str], held_labels: Sequence[dict], embed: EmbedFn,
                     n_misses: int = 12) -> Coverage:
    """:class:`Coverage` of ``held_texts`` by ``train_texts`` under ``embed`` (rows L2-normalised here, so any
    embedding works; the shipped one already is)."""
    if not len(train_texts) or not len(held_texts):
        raise ValueError("text coverage needs at least one training and one held-out instruction")
    sentences = sorted(set(train_texts))
    index = {s: i for i, s in enumerate(sentences)}
    label_sets = [{f: set() for f in FIELDS} for _ in sentences]
    for text, lab in zip(train_texts, train_labels):
        for f in FIELDS:
            label_sets[index[text]][f].add(lab[f])
    held_unique = sorted(set(held_texts))

    def unit(x):
        x = np.asarray(x, dtype=np.float64)
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    e_train, e_held = unit(embed(sentences)), unit(embed(held_unique))
    nearest_of = dict(zip(held_unique, np.argmax(e_held @ e_train.T, axis=1)))
    held_row = {t: i for i, t in enumerate(held_unique)}
    train_rows = np.array([index[t] for t in train_texts])
    centroids = {}
    for f in FIELDS:
        values = sorted({lab[f] for lab in train_labels if _measured(f, lab[f])})
        if values:
            member = np.array([[lab[f] == v for lab in train_labels] for v in values], dtype=np.float64)
            c = unit(member @ e_train[train_rows])  # (values, dim): frequency-weighted mean direction
            centroids[f] = (values, c)
    probes = {f: _ridge_probe(e_train[train_rows], [lab[f] for lab in train_labels], f) for f in FIELDS}
    hits = {f: [] for f in FIELDS}
    chits = {f: [] for f in FIELDS}
    phits = {f: [] for f in FIELDS}
    misses = []
    for text, lab in zip(held_texts, held_labels):
        j = int(nearest_of[text])
        for f in FIELDS:
            if not _measured(f, lab[f]):
                continue
            ok = lab[f] in label_sets[j][f]
            hits[f].append(ok)
            if not ok and len(misses) < n_misses:
                misses.append((text, sentences[j], f))
            if f in centroids:
                values, c = centroids[f]
                chits[f].append(values[int(np.argmax(c @ e_held[held_row[text]]))] == lab[f])
            if probes[f] is not None:
                values, w = probes[f]
                phits[f].append(values[int(np.argmax(np.append(e_held[held_row[text]], 1.0) @ w))] == lab[f])
    return Coverage(kind, len(held_texts), len(sentences), sum(t in index for t in held_texts),
                    {f: (float(np.mean(h)) if h else None) for f, h in hits.items()},
                    {f: (float(np.mean(h)) if h else None) for f, h in chits.items()},
                    {f: (float(np.mean(h)) if h else None) for f, h in phits.items()},
                    {f: len(h) for f, h in hits.items()}, misses)


def _ridge_probe(x: np.ndarray, values: Sequence[str], field: str, ridge: float = 0.1):
    """``(labels, weights (dim + 1, labels))`` of a ridge classifier on rows ``x`` (bias column appended) for the
    measured ``values`` (``None`` with fewer than two labels). ``ridge`` is relative to the mean diagonal of
    ``x.T @ x``, so it does not depend on how many rows are drawn."""
    keep = np.array([_measured(field, v) for v in values])
    labels = sorted({v for v, k in zip(values, keep) if k})
    if len(labels) < 2:
        return None
    xs = np.concatenate([x[keep], np.ones((int(keep.sum()), 1))], axis=1)
    y = np.array([[v == lab for lab in labels] for v, k in zip(values, keep) if k], dtype=np.float64)
    gram = xs.T @ xs
    w = np.linalg.solve(gram + ridge * np.trace(gram) / len(gram) * np.eye(len(gram)), xs.T @ y)
    return labels, w


def _measured(field: str, value: str) -> bool:
    """Whether a label value is measured: not ``"-"``, and for the side only left/right."""
    return value != "-" and (field != "side" or value in ("left", "right"))


def triplet_config(config_path: Path | None, kind: str, heldout: bool):
    """The sampler settings: training draws with the training config's triplet settings (model v2's mirroring
    swaps left/right words), held-out draws as ``models.eval`` makes its test sets (``ratios={kind: 1}``)."""
    from .triplets import TripletConfig
    if heldout:
        return TripletConfig(ratios={kind: 1.0})
    cfg = json.loads(Path(config_path or V2_CONFIG).read_text())
    data = cfg.get("data", {})
    return TripletConfig.from_dict({**data.get("triplets", {}), "fixed_pairs_only": bool(data.get("fixed_pairs_only")),
                                    "ratios": {kind: 1.0}})


def draw(corpus, split: str, kind: str, n: int, seed: int, config, instructions_path: Path | None = None,
         batch: int = 500) -> tuple[list[str], list[dict], list[str]]:
    """``n`` instructions of ``kind``, their labels and the sampler's details from a :class:`~models.data.triplets.TripletSampler` on
    ``corpus`` (phrasings of ``split``; ``instructions_path`` swaps in another phrasing file)."""
    from .triplets import TripletSampler
    sampler = TripletSampler(corpus=corpus, split=split, config=config)
    if instructions_path is not None:
        sampler.instructions = Instructions(split, instructions_path)
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    texts, labels, details = [], [], []
    while len(texts) < n:
        b = sampler.sample(min(batch, n - len(texts)), rng)
        texts += b["instruction"]
        labels += [labels_of(d) for d in b["detail"]]
        details += b["detail"]
    return texts, labels, details


def mirror_closure(texts: Sequence[str], labels: Sequence[dict], details: Sequence[str]):
    """``texts``/``labels`` plus the mirror image of each (the sampler's own swap of "left"/"right" in the
    instruction and the detail), for the instructions whose mirror differs."""
    from .triplets import swap_sides
    out_t, out_l = list(texts), list(labels)
    for text, detail in zip(texts, details):
        mirrored = swap_sides(text)
        if mirrored != text:
            out_t.append(mirrored)
            out_l.append(labels_of(swap_sides(detail)))
    return out_t, out_l


def text_coverage(embed: EmbedFn, train_corpus, heldout_corpus, heldout_split: str = "test",
                  kinds: Sequence[str] = KINDS, n_train: int = 10000, n_heldout: int = 2000, seed: int = 0,
                  instructions_path: Path | None = None, config_path: Path | None = None) -> list[Coverage]:
    """:class:`Coverage` per kind (see the module docstring). Fixed seeds: the held-out draws depend only on
    ``seed`` and the held-out phrasings, so two phrasing files with the same held-out sets are measured on the
    same held-out instructions."""
    out = []
    for kind in kinds:
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}: expected one of {KINDS}")
        train_config = triplet_config(config_path, kind, False)
        tr = draw(train_corpus, "train", kind, n_train, seed, train_config, instructions_path)
        if train_config.mirror_prob > 0:
            tr = mirror_closure(*tr)
        he = draw(heldout_corpus, heldout_split, kind, n_heldout, seed + 1, triplet_config(config_path, kind, True),
                  instructions_path)
        out.append(nearest_coverage(kind, tr[0], tr[1], he[0], he[1], embed))
    return out


def coverage_table(results: Sequence[Coverage], markdown: bool = False) -> str:
    head = ["kind", "measure", "held-out", "train sentences", "content %", "part %", "side %", "amount %"]
    rows = [head] + [row for r in results for row in r.rows()]
    if markdown:
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(head)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows[1:]])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)
