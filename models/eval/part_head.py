"""Model v2's part head, when the evaluated weights ship one: its accuracy on test-split triplets.

The head is a separate ONNX file listed in the weights' ``manifest.json`` under the role ``"part_head"``
(``files.part_head = {"path", "sha256", "bytes"}``, like every other role): input the instruction's text
embedding ``(B, 384)`` float32, output the probabilities ``(B, 5)`` that the edit changes each of
:data:`motionrefit_addon.core.skeleton.EDIT_PARTS` (left arm, right arm, legs, head/torso, root), in the
order of the manifest's ``constants.edit_parts`` when it lists one (the exporter does). The
manifest is read directly (the role may be newer than this add-on's manifest reader) and the file's size
and sha256 are checked before it is opened.

Labels: the ``parts`` of test-split triplets from ``TripletSampler(split="test")`` with the training mix of
kinds (body part, style, adjustment, temporal) and held-out phrasings (:func:`models.data.triplets.changed_parts`).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from motionrefit_addon.core.skeleton import EDIT_PARTS

from . import measures as X

ROLE = "part_head"
PART_SEED = 20261216


def find_part_head(folder: Path) -> Path | None:
    """The part head's ONNX file in weights ``folder`` (size and sha256 verified), or ``None`` when the
    manifest lists no ``part_head`` role. Raises ``ValueError`` when it is listed but missing or altered."""
    from motionrefit_addon.core.weights import sha256_of

    manifest = Path(folder) / "manifest.json"
    if not manifest.is_file():
        return None
    entry = (json.loads(manifest.read_text()).get("files") or {}).get(ROLE)
    if entry is None:
        return None
    path = Path(folder) / entry["path"]
    if not path.is_file():
        raise ValueError(f"{manifest} lists a {ROLE} at {entry['path']} but the file is missing: re-export the weights")
    if path.stat().st_size != int(entry["bytes"]) or sha256_of(path) != str(entry["sha256"]).lower():
        raise ValueError(f"{path} does not match its size/sha256 in {manifest}: re-export the weights")
    return path


class PartHead:
    """The ONNX part head: ``PartHead(path)(text (B, 384)) -> (B, 5)`` float64 probabilities."""

    def __init__(self, path: Path, threads: int = 1):
        from motionrefit_addon.core.weights import open_session

        self.path = Path(path)
        self.session = open_session(self.path, threads=threads)
        self._input = self.session.get_inputs()[0].name
        self._output = self.session.get_outputs()[0].name

    def __call__(self, text: np.ndarray) -> np.ndarray:
        out = self.session.run([self._output], {self._input: np.ascontiguousarray(text, dtype=np.float32)})[0]
        return np.asarray(out, np.float64)


def part_test_cases(embed, cases: int, seed: int = PART_SEED, split: str = "test", corpus=None) -> dict:
    """``{"text_emb" (n, 384), "parts" (n, 5), "kind", "instruction"}`` of ``cases`` test-split triplets."""
    from models.data.triplets import TripletSampler

    b = TripletSampler(corpus=corpus, split=split).sample(cases, np.random.default_rng(seed))
    return {"text_emb": np.asarray(embed(list(b["instruction"])), np.float32), "parts": np.asarray(b["parts"]),
            "kind": list(b["kind"]), "instruction": list(b["instruction"])}


def evaluate_part_head(folder: Path, embed, cases: int = 512, *, threads: int = 1, split: str = "test",
                       corpus=None) -> dict:
    """``{"status": "ok", "accuracy": {...}, "by_kind": {...}, ...}`` or ``{"status": "skipped: ..."}`` when
    the weights ship no part head."""
    from .pipeline import _display

    path = find_part_head(folder)
    if path is None:
        return {"status": f"skipped: {_display(folder)} ships no '{ROLE}' (the manifest has no such role)"}
    head = PartHead(path, threads=threads)
    data = part_test_cases(embed, cases, split=split, corpus=corpus)
    probs = head(data["text_emb"])
    order = (json.loads((Path(folder) / "manifest.json").read_text()).get("constants") or {}).get("edit_parts")
    if order is not None:   # the head's columns, as the exporter lists them: bring them into EDIT_PARTS order
        if sorted(order) != sorted(EDIT_PARTS) or len(order) != probs.shape[1]:
            raise ValueError(f"constants.edit_parts {order} of {folder} is not a permutation of {list(EDIT_PARTS)}")
        probs = probs[:, [order.index(name) for name in EDIT_PARTS]]
    out = {"status": "ok", "file": _display(path), "cases": cases, "accuracy": X.part_accuracy(probs, data["parts"]),
           "label_rate": {k: 100.0 * float(v) for k, v in zip(EDIT_PARTS, data["parts"].mean(axis=0))}}
    kinds = np.array(data["kind"])
    out["by_kind"] = {k: X.part_accuracy(probs[kinds == k], data["parts"][kinds == k])["exact"]
                      for k in sorted(set(kinds))}
    return out


def affect_agreement(free: list[tuple[str, ...]], labels: np.ndarray, kinds: list[str]) -> dict:
    """How Affect = Auto's resolved free parts ``free`` (one closed tuple per case) compare with the parts the test
    triplets' edits changed (``labels (n, 5)``, closed the same way: legs and root together), per kind:
    ``exact`` % (the same set), ``no wrong lock`` % (every changed part is free: the lock took nothing the edit
    needed) and ``locks nothing`` % (Auto freed the whole body)."""
    from motionrefit_addon.core.affect import PARTS, closed_parts

    truth = [closed_parts(n for n, v in zip(EDIT_PARTS, row) if v > 0.5) for row in np.asarray(labels)]
    out = {}
    for kind in sorted(set(kinds)):
        idx = [i for i, k in enumerate(kinds) if k == kind]
        out[kind] = {"cases": len(idx),
                     "exact": 100.0 * float(np.mean([set(free[i]) == set(truth[i]) for i in idx])),
                     "no wrong lock": 100.0 * float(np.mean([set(truth[i]) <= set(free[i]) for i in idx])),
                     "locks nothing": 100.0 * float(np.mean([tuple(free[i]) == PARTS for i in idx]))}
    return out


def evaluate_affect(folder: Path, embed, cases: int = 512, *, split: str = "test", corpus=None) -> dict:
    """Affect = Auto on the test split's triplets (:func:`part_test_cases`), for the weights' part head (when they
    ship one) and for the word rule (:class:`motionrefit_addon.core.affect.WordRule`, what weights without a part
    head get) and, with a part head, for what Auto does with both (``core.affect.resolve_affect`` as the add-on
    runs it: a part free when either frees it, a named half of the body exactly that half):
    ``{"part_head": agreement or None, "word_rule": agreement, "auto": agreement}`` (:func:`affect_agreement`)."""
    from motionrefit_addon.core.affect import PartHead as AddonPartHead
    from motionrefit_addon.core.affect import parts_from_probabilities, resolve_affect
    from motionrefit_addon.core.weights import open_session

    data = part_test_cases(embed, cases, split=split, corpus=corpus)
    out = {"cases": cases, "split": split, "part_head": None}
    path = find_part_head(folder)
    if path is not None:
        head = PartHead(path)
        probs = head(data["text_emb"])
        order = (json.loads((Path(folder) / "manifest.json").read_text()).get("constants") or {}).get("edit_parts")
        if order is not None:
            probs = probs[:, [order.index(name) for name in EDIT_PARTS]]
        heads = [parts_from_probabilities(p) for p in probs]
        out["part_head"] = affect_agreement(heads, data["parts"], data["kind"])
    words = [resolve_affect("auto", t).parts for t in data["instruction"]]
    out["word_rule"] = affect_agreement(words, data["parts"], data["kind"])
    if path is not None:  # what Auto does with these weights, through the add-on's own part head session
        addon_head = AddonPartHead(open_session(path, threads=1), order, where=str(path))
        auto = [resolve_affect("auto", t, embedding=e, part_head=addon_head).parts
                for t, e in zip(data["instruction"], np.asarray(data["text_emb"], np.float32))]
        out["auto"] = affect_agreement(auto, data["parts"], data["kind"])
    return out
