"""Templated edit instructions from ``annotations/instructions.json``.

Every phrase list in the file is split into a ``train`` set and a disjoint ``heldout`` set.
Samplers built for ``split="train"`` draw only train phrasings; ``"val"``/``"test"`` draw only
held-out ones (templates *and* fillers), so validation measures generalisation to new wording.
"""
from __future__ import annotations

import json
import re
import string
from pathlib import Path

import numpy as np

ANNOTATIONS = Path(__file__).resolve().parent / "annotations"
_SPACES = re.compile(r"\s+")


def phrasing_set(split: str) -> str:
    """``"train"`` for the training split, ``"heldout"`` for ``"val"``/``"test"``."""
    if split == "train":
        return "train"
    if split in ("val", "test"):
        return "heldout"
    raise ValueError(f"unknown split {split!r}: expected 'train', 'val' or 'test'")


class Instructions:
    """Renders instructions for one phrasing set (``"train"`` or ``"heldout"``)."""

    def __init__(self, split: str = "train", path: Path | None = None):
        self.which = phrasing_set(split)
        self.data = json.loads(Path(path or ANNOTATIONS / "instructions.json").read_text())

    # -- phrase pickers ---------------------------------------------------------------
    def _pick(self, phrases: dict, rng: np.random.Generator) -> str:
        options = phrases[self.which]
        return options[int(rng.random() * len(options))]

    def content(self, content: str, form: str, rng: np.random.Generator) -> str:
        """``form`` in imperative / third / gerund, e.g. ("wave-right-hand", "third") -> "waves their right hand"."""
        if content not in self.data["contents"]:
            raise KeyError(f"no phrasings for content {content!r} in instructions.json")
        return self._pick(self.data["contents"][content][form], rng)

    def render(self, template: str, rng: np.random.Generator, **fields: str) -> str:
        """Fill a template; whitespace is collapsed and the first letter kept as written."""
        text = template.format(**fields)
        return _SPACES.sub(" ", text).strip().replace(" ,", ",")

    def template(self, kind: str, rng: np.random.Generator, exclude: tuple[str, ...] = ()) -> str:
        options = [t for t in self.data["templates"][kind][self.which] if not any(x in t for x in exclude)]
        return options[int(rng.integers(len(options)))]

    # -- one sentence per edit kind ---------------------------------------------------
    def body_part(self, target_content: str, source_content: str, part: str, name_part: bool,
                  rng: np.random.Generator, mention_source: bool = True) -> str:
        """Instruction for a body-part replacement: the target content on ``part`` over the source.

        ``name_part``: use a template naming the body part (for contents whose phrase does not).
        ``mention_source``: templates may say what the rest of the body keeps doing ("... while
        walking"); callers pass False when the edit overwrites the source content's own body part."""
        exclude = ("{source_gerund}",) if (source_content == target_content or not mention_source) else ()
        kind = "body_part_with_part" if name_part else "body_part"
        t = self.template(kind, rng, exclude)
        return self.render(t, rng, imperative=self.content(target_content, "imperative", rng),
                           third=self.content(target_content, "third", rng),
                           gerund=self.content(target_content, "gerund", rng),
                           source_gerund=self.content(source_content, "gerund", rng),
                           part=self._pick(self.data["parts"][part], rng))

    def style(self, style: str, content: str, half: str | None, rng: np.random.Generator) -> str:
        """Instruction for a style transfer of ``content`` to ``style`` (whole body, or ``half`` in upper/lower)."""
        if style not in self.data["styles"]:
            raise KeyError(f"no phrasings for style {style!r} in instructions.json")
        s = self.data["styles"][style]
        t = self.template("style_half" if half else "style", rng)
        return self.render(t, rng, adjective=self._pick(s["adjective"], rng), manner=self._pick(s["manner"], rng),
                           imperative=self.content(content, "imperative", rng),
                           third=self.content(content, "third", rng), gerund=self.content(content, "gerund", rng),
                           half=self._pick(self.data["halves"][half], rng) if half else "")

    def adjustment(self, adjustment: str, amount: str, content: str, side: str | None,
                   rng: np.random.Generator) -> str:
        """Instruction for a fine-grained adjustment (``amount`` in small/medium/large)."""
        t = self._pick(self.data["adjust"][adjustment], rng)
        return self.render(t, rng, amount=self._pick(self.data["amount"][amount], rng),
                           more=self._pick(self.data["more"][amount], rng),
                           side=self._pick(self.data["sides"][side], rng) if side else "",
                           imperative=self.content(content, "imperative", rng))

    def temporal(self, instruction: str, when: str, rng: np.random.Generator) -> str:
        """Wrap an instruction with when it applies (``when`` in start/middle/end)."""
        t = self.template("temporal", rng)
        w = self._pick(self.data["when"][when], rng)
        return self.render(t, rng, instruction=instruction, when=w, When=w[:1].upper() + w[1:])

    # -- introspection for tests ---------------------------------------------------------
    def all_phrases(self) -> set[str]:
        """Every phrase (template or filler) of this phrasing set."""
        out: set[str] = set()

        def walk(node):
            if isinstance(node, dict):
                if self.which in node and isinstance(node[self.which], list):
                    out.update(node[self.which])
                else:
                    for v in node.values():
                        walk(v)
        walk({k: v for k, v in self.data.items() if k != "about"})
        return out


def template_fields(template: str) -> set[str]:
    """Placeholder names of a template string."""
    return {f for _, f, _, _ in string.Formatter().parse(template) if f}
