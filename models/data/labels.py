"""Clip identifiers and labels of the Bandai Namco corpus.

A clip id is the source file stem, ``dataset-{1,2}_{content}_{style}_{NNN}`` (contents and styles
use hyphens, never underscores). Each file is one *take*; ``take`` is ``NNN``. The JSON next to
each BVH indexes ``cfg/content_label.txt`` / ``cfg/style_label.txt`` and agrees with the stem.
"""
from __future__ import annotations

import re
from dataclasses import asdict, dataclass

_STEM = re.compile(r"^(dataset-[12])_([a-z-]+)_([a-z-]+)_(\d{3})$")


@dataclass(frozen=True)
class ClipLabels:
    """Labels of one clip: ``id`` (file stem), ``dataset`` ("dataset-1"/"dataset-2"), ``content``
    (e.g. "walk", "wave-right-hand"), ``style`` (e.g. "normal", "old"), ``take`` ("001") and
    ``source`` (the BVH path relative to the unpacked Bandai folder)."""

    id: str
    dataset: str
    content: str
    style: str
    take: str
    source: str = ""

    @property
    def cell(self) -> tuple[str, str, str]:
        """The stratification cell ``(dataset, content, style)``."""
        return (self.dataset, self.content, self.style)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ClipLabels":
        return cls(**{k: d[k] for k in ("id", "dataset", "content", "style", "take", "source") if k in d})


def parse_stem(stem: str, source: str = "") -> ClipLabels:
    """Labels from a Bandai file stem such as ``dataset-2_wave-left-hand_elderly_012``.

    Raises ``ValueError`` naming the expected pattern for any other name."""
    m = _STEM.match(stem)
    if not m:
        raise ValueError(f"not a Bandai clip name: {stem!r} (expected dataset-N_content_style_NNN)")
    dataset, content, style, take = m.groups()
    return ClipLabels(stem, dataset, content, style, take, source)
