"""The blob store: content-addressed, lossless, crash-safe, on a local folder and on a real
S3-compatible server over HTTP (moto's standalone server on loopback)."""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest

from store.blobs import LocalBlobStore, S3BlobStore, sha256_hex
from store.errors import NotFound


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def s3_server():
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return LocalBlobStore(tmp_path / "blobs")
    from store.config import load_settings

    settings = load_settings(
        blob_backend="s3", s3_endpoint_url=request.getfixturevalue("s3_server"), s3_bucket=f"b{os.getpid()}-{id(tmp_path)}",
        s3_access_key_id="test", s3_secret_access_key="test",
    )
    s3 = S3BlobStore.from_settings(settings)
    s3.ensure_bucket()
    return s3


def test_bytes_are_named_by_their_sha256_and_come_back(store):
    digest = store.put_bytes(b"garment")
    assert digest == sha256_hex(b"garment")
    assert store.get_bytes(digest) == b"garment"
    assert store.put_bytes(b"garment") == digest  # idempotent


@pytest.mark.parametrize(
    "array",
    [
        np.random.default_rng(0).random((20_000, 3), dtype=np.float32),
        np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8),
        np.zeros((480, 640), dtype=bool),
    ],
    ids=["xyz-float32", "rgb-uint8", "mask-bool"],
)
def test_arrays_come_back_bit_identical(store, array):
    back = store.get_array(store.put_array(array))
    assert back.dtype == array.dtype and back.shape == array.shape
    assert np.array_equal(back, array)


def test_arrays_are_compressed(store):
    mask = np.zeros((480, 640), dtype=bool)
    mask[100:300, 200:400] = True
    digest = store.put_array(mask)
    assert len(store.get_bytes(digest)) < mask.nbytes / 20


def test_missing_blob_is_not_found(store):
    with pytest.raises(NotFound):
        store.get_bytes("0" * 64)
    assert not store.exists("0" * 64)


def test_a_malformed_name_is_refused(store):
    with pytest.raises(ValueError, match="not a sha256"):
        store.get_bytes("../../etc/passwd")


def test_a_crash_mid_write_leaves_no_blob_under_its_name(tmp_path, monkeypatch):
    store = LocalBlobStore(tmp_path)

    def power_cut(_fd):
        raise OSError("power cut")

    monkeypatch.setattr(os, "fsync", power_cut)
    with pytest.raises(OSError, match="power cut"):
        store.put_bytes(b"half written")
    digest = sha256_hex(b"half written")
    assert not store.exists(digest)
    assert [path.name for path in tmp_path.rglob("*") if path.is_file()] == []


def test_corruption_is_detected(tmp_path):
    store = LocalBlobStore(tmp_path)
    digest = store.put_bytes(b"original")
    store.path(digest).write_bytes(b"tampered")
    with pytest.raises(ValueError, match="corrupt"):
        store.get_bytes(digest)


def test_a_local_store_makes_its_folder_at_the_first_write_not_when_opened(tmp_path):
    """Opening the store (every test's app, ``foldloop status``) leaves no empty var/blobs behind."""
    root = tmp_path / "var" / "blobs"
    store = LocalBlobStore(root)
    assert not root.exists()
    assert not store.exists(sha256_hex(b"x"))
    with pytest.raises(NotFound):
        store.get_bytes(sha256_hex(b"x"))
    assert not root.exists()
    digest = store.put_bytes(b"x")
    assert store.get_bytes(digest) == b"x" and root.is_dir()
