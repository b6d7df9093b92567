"""The errors an edit raises on purpose, and cancellation (bpy-free, numpy-free).

Every error :meth:`core.engine.Editor.edit` raises on purpose is an :class:`EditError` whose message
says what is wrong and how to fix it; the input is left untouched. ``except EditError`` catches them
all; :class:`Cancelled` is separate (a cancelled edit is not a failure).
"""
from __future__ import annotations

from typing import Callable


class EditError(Exception):
    """Base of every error an edit raises on purpose (the input is left untouched)."""


class SettingsError(EditError, ValueError):
    """An edit setting is of the wrong type, not finite or out of range (see :mod:`core.settings`).

    ``name`` is the setting's field name in :class:`~core.settings.EditSettings` (e.g. ``"guidance"``),
    so that a front end can name its own spelling of the option (``--guidance``, the batch key)."""

    def __init__(self, name: str, message: str):
        self.name = name
        super().__init__(message)


class InstructionError(EditError, ValueError):
    """The instruction is empty, blank or not text."""


class ClipTooShortError(EditError, ValueError):
    """The clip is shorter than one model window (16 frames at 10 fps = 1.5 s)."""


class FrameRangeError(SettingsError):
    """``frames`` is malformed or lies (partly) outside the clip."""

    def __init__(self, message: str):
        super().__init__("frames", message)


class WeightsUnavailableError(EditError):
    """The network weights are missing, fail their sha256 check, or do not load."""


class ModelOutputError(EditError):
    """The networks produced non-finite numbers."""


class Cancelled(Exception):
    """The edit was cancelled (the ``cancel`` flag was set); nothing was modified."""


def cancel_check(cancel) -> Callable[[], bool]:
    """``cancel`` (``None``, a ``threading.Event``-like object with ``is_set()``, or a callable returning
    bool) as a function ``() -> bool``; ``TypeError`` for anything else."""
    if cancel is None:
        return lambda: False
    if hasattr(cancel, "is_set"):
        return lambda: bool(cancel.is_set())
    if callable(cancel):
        return lambda: bool(cancel())
    raise TypeError("cancel must be a callable returning bool or a threading.Event")


def raise_if_cancelled(is_cancelled: Callable[[], bool]) -> None:
    """Raise :class:`Cancelled` when ``is_cancelled()`` is true."""
    if is_cancelled():
        raise Cancelled("motion edit cancelled")
