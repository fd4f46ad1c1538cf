"""The installed FoldLoop version, defined once at the bottom of the import graph so that every
package (the export's file metadata, the ``foldloop`` console script) can say which code wrote
what without importing the layers above it."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("foldloop")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
