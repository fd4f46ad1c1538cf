"""FoldLoop: human-in-the-loop annotation and online learning for robotic garment folding."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("foldloop")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
