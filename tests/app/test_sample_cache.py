"""The per-process caches of the annotation path (app.sample_cache): bounded, and read-only
where their values are shared."""

from __future__ import annotations

import numpy as np
import pytest

from app.sample_cache import Cache, CachedArrays
from store.blobs import LocalBlobStore


def test_a_cache_builds_each_key_once_and_keeps_the_most_recent_within_its_budget():
    built = []
    cache: Cache[str] = Cache(budget=10, size=len)
    build = lambda key: lambda: built.append(key) or key * 4  # noqa: E731  (4 units each)
    assert cache.get("a", build("a")) == "aaaa" and cache.get("a", build("a")) == "aaaa"
    cache.get("b", build("b"))
    cache.get("a", build("a"))  # a is now the most recently used
    cache.get("c", build("c"))  # 12 units > 10: the least recently used (b) goes
    assert built == ["a", "b", "c"] and len(cache) == 2
    cache.get("b", build("b"))
    assert built == ["a", "b", "c", "b"]


def test_cached_arrays_decode_a_blob_once_and_hand_out_read_only_arrays(tmp_path, monkeypatch):
    blobs = LocalBlobStore(tmp_path / "blobs")
    digest = blobs.put_array(np.arange(12, dtype=np.float32).reshape(4, 3))
    cached = CachedArrays(blobs)
    decoded = []
    real = blobs.get_array
    monkeypatch.setattr(blobs, "get_array", lambda d: decoded.append(d) or real(d))
    first, again = cached.get_array(digest), cached.get_array(digest)
    assert first is again and decoded == [digest]
    with pytest.raises(ValueError):
        first[0, 0] = 1.0  # shared by every request: nobody may change it in place
    assert cached.get_bytes(digest) == blobs.get_bytes(digest)  # bytes pass through
