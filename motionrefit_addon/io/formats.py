"""Output formats without bpy: a ``{suffix: writer}`` registry (``.blend`` is the Blender layer's).

``write_clip(clip, path)`` writes by the path's suffix (lower case); every writer writes atomically
(a temporary file next to the target, :func:`core.atomic.temp_path`, then ``os.replace``), so a failure
leaves no partial file.
A new format is one :func:`register_writer` call::

    @register_writer(".abc")
    def _write_abc(clip, path): ...

The edited clip's ``meta["name"]`` names the animation where the format has names (USD prims).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from ..core.atomic import temp_path
from ..core.clip import Clip

Writer = Callable[[Clip, Path], Path]

#: Output writers by lower-case suffix (``.usd``, ``.usda``, ``.usdc``, ``.bvh``, ``.npz``).
WRITERS: dict[str, Writer] = {}


def register_writer(*suffixes: str) -> Callable[[Writer], Writer]:
    """Decorator: register ``writer(clip, path) -> path`` for each suffix (``".bvh"``)."""
    def add(writer: Writer) -> Writer:
        for suffix in suffixes:
            WRITERS[suffix.lower()] = writer
        return writer
    return add


def writer_for(path: str | os.PathLike) -> Writer:
    """The writer of ``path``'s suffix; ``ValueError`` naming the known suffixes otherwise."""
    suffix = Path(path).suffix.lower()
    try:
        return WRITERS[suffix]
    except KeyError:
        raise ValueError(f"{Path(path).name!r}: unsupported output type; use one of {', '.join(WRITERS)}") from None


def write_clip(clip: Clip, path: str | os.PathLike) -> Path:
    """Write ``clip`` to ``path`` by its suffix (atomically); returns the path written."""
    path = Path(path)
    return writer_for(path)(clip, path)


@register_writer(".usd", ".usda", ".usdc")
def _write_usd(clip: Clip, path: Path) -> Path:
    from .usd import write_usd_skel
    return write_usd_skel(clip, path)


@register_writer(".npz")
def _write_npz(clip: Clip, path: Path) -> Path:
    from .npz import write_npz
    return write_npz(clip, path)


@register_writer(".bvh")
def _write_bvh(clip: Clip, path: Path) -> Path:
    from .bvh import write_bvh
    tmp = temp_path(path)
    try:
        write_bvh(clip, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
