"""Demo material the project makes itself (no external files): a procedural walk cycle."""
from .walk import walk_clip

__all__ = ["walk_clip"]
