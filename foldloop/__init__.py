"""FoldLoop: human-in-the-loop annotation and online learning for robotic garment folding."""

from store.version import __version__

__all__ = ["__version__"]
