"""What the annotation path builds of a sample once per web process, not once per request.

A logged sample never changes what the annotation path reads of it: its arrays are
content-addressed blobs (a name is the hash of its bytes) and its prediction, executed action
and camera are written once, with the row. So a decoded cloud, the lease-independent part of the
``/api/sample`` reply and the 3D view's scene can be kept and reused by every request for that
sample (a lease, its fetch, its checks, its judgements, its submit), by every thread. Before,
one cycle decoded the same cloud four times and rebuilt the scene's colour groups (k-means over
every point) on every draw.

Kept values are shared between threads, so they are made read-only (arrays) or never mutated
by their users (dicts); each cache holds its most recently used entries up to a byte budget.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

import numpy as np

from store.blobs import BlobStore

Value = TypeVar("Value")

ARRAY_BYTES = 256 * 2**20  # decoded arrays: about 800 clouds of 20k points with their colours
PAYLOADS = 256  # /api/sample replies (each about the size of its cloud on the wire)


class Cache(Generic[Value]):
    """The values of a pure function of their key, most recently used first, at most
    ``budget`` in total ``size``. Two threads that miss the same key at once may both build
    it; the second result replaces the first, and either is right."""

    def __init__(self, budget: int, size: Callable[[Value], int] = lambda _value: 1) -> None:
        self._budget, self._size = budget, size
        self._entries: OrderedDict[Hashable, tuple[Value, int]] = OrderedDict()
        self._used = 0
        self._lock = threading.Lock()

    def get(self, key: Hashable, build: Callable[[], Value]) -> Value:
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry[0]
        value = build()  # outside the lock: building may read the store
        size = self._size(value)
        with self._lock:
            if key in self._entries:
                self._used -= self._entries.pop(key)[1]
            self._entries[key] = (value, size)
            self._used += size
            while self._used > self._budget and len(self._entries) > 1:
                self._used -= self._entries.popitem(last=False)[1][1]
        return value

    def __len__(self) -> int:
        return len(self._entries)


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)  # shared by every request: nobody may change it in place
    return array


class CachedArrays(BlobStore):
    """A blob store whose decoded arrays are kept (read-only) once read: the blob store the
    annotation path hands to the store's operations (``load_arrays``, ``submit_annotation``),
    so they decode a cloud once per process instead of once per call. Bytes pass through."""

    def __init__(self, blobs: BlobStore, budget: int = ARRAY_BYTES) -> None:
        self.inner = blobs
        self._decoded: Cache[np.ndarray] = Cache(budget, size=lambda array: array.nbytes)

    def get_array(self, digest: str) -> np.ndarray:
        return self._decoded.get(digest, lambda: _frozen(self.inner.get_array(digest)))

    def _write(self, digest: str, data: bytes) -> None:
        self.inner._write(digest, data)

    def _read(self, digest: str) -> bytes:
        return self.inner._read(digest)

    def _exists(self, digest: str) -> bool:
        return self.inner._exists(digest)


def cached_arrays(app: Any) -> CachedArrays:
    """The app's decoded-array cache over its blob store, made at the first use (one per web process)."""
    cache = app.extensions.get("foldloop.cached_arrays")
    if cache is None:
        cache = app.extensions.setdefault("foldloop.cached_arrays", CachedArrays(app.extensions["foldloop.store"][1]))
    return cache


def sample_payloads(app: Any) -> Cache[dict[str, Any]]:
    """The app's ``/api/sample`` replies by (sample id, arrays asked for), less the lease's own fields."""
    cache = app.extensions.get("foldloop.sample_payloads")
    if cache is None:
        cache = app.extensions.setdefault("foldloop.sample_payloads", Cache(PAYLOADS))
    return cache
