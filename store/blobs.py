"""Content-addressed blob store: bytes and numpy arrays, named by the sha256 of what is stored.

Two backends behind one interface: a local folder (the default, ``var/blobs``) and any
S3-compatible object store (MinIO in ``docker-compose.yml``). Writes are idempotent: the same
content always has the same name, so a retried write is harmless, and a blob is always written
before the row that names it.

Arrays are stored losslessly as ``.npy`` bytes compressed with zstd, so dtype and shape come
back exactly (float32 xyz stays float32, uint8 colours stay uint8).
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import tempfile
import threading
from abc import ABC, abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zstandard

from store.errors import NotFound

if TYPE_CHECKING:
    from store.config import Settings

_HASH = re.compile(r"^[0-9a-f]{64}$")
_ZSTD_LEVEL = 3
ARRAY_MAGIC = b"FLA1"  # FoldLoop array, version 1: magic + zstd(.npy)
# np.load parses the .npy header with ast.literal_eval, and CPython 3.11's AST constructor is not
# safe in threads at once: bench.http_annotation's server threads got "SystemError: AST
# constructor recursion depth mismatch" (a 500 on submit). Loading a decompressed array is a copy.
_NPY_HEADER_LOCK = threading.Lock()


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def encode_array(array: np.ndarray) -> bytes:
    """Lossless, compressed bytes for an array; deterministic, so equal arrays share a blob."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return ARRAY_MAGIC + zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(buffer.getvalue())


def decode_array(data: bytes) -> np.ndarray:
    if not data.startswith(ARRAY_MAGIC):
        raise ValueError("blob is not a FoldLoop array (missing FLA1 header)")
    raw = zstandard.ZstdDecompressor().decompress(data[len(ARRAY_MAGIC):])
    with _NPY_HEADER_LOCK:
        return np.load(io.BytesIO(raw), allow_pickle=False)


def _check_hash(digest: str) -> str:
    if not _HASH.match(digest):
        raise ValueError(f"not a sha256 blob name: {digest!r}")
    return digest


class BlobStore(ABC):
    """Bytes in, sha256 out. Subclasses only move bytes; hashing and encoding live here."""

    def put_bytes(self, data: bytes) -> str:
        digest = sha256_hex(data)
        if not self.exists(digest):
            self._write(digest, data)
        return digest

    def get_bytes(self, digest: str) -> bytes:
        data = self._read(_check_hash(digest))
        if sha256_hex(data) != digest:
            raise ValueError(f"blob {digest} is corrupt: its content no longer matches its name")
        return data

    def put_array(self, array: np.ndarray) -> str:
        return self.put_bytes(encode_array(array))

    def get_array(self, digest: str) -> np.ndarray:
        return decode_array(self.get_bytes(digest))

    def exists(self, digest: str) -> bool:
        return self._exists(_check_hash(digest))

    @abstractmethod
    def _write(self, digest: str, data: bytes) -> None: ...

    @abstractmethod
    def _read(self, digest: str) -> bytes:
        """Return the stored bytes or raise ``NotFound``."""

    @abstractmethod
    def _exists(self, digest: str) -> bool: ...


class LocalBlobStore(BlobStore):
    """Blobs as files ``<root>/ab/abcdef...``. A write goes to a temporary file in the same
    folder, is fsynced, then renamed, so a crash never leaves half a blob under a real name."""

    def __init__(self, root: Path) -> None:
        # the folder is made by the first write, not here: a process that only opens the store
        # (a test's app, ``foldloop status``) leaves no empty var/blobs behind
        self.root = Path(root)

    def path(self, digest: str) -> Path:
        return self.root / digest[:2] / digest

    def _write(self, digest: str, data: bytes) -> None:
        target = self.path(digest)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, temporary = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, target)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise

    def _read(self, digest: str) -> bytes:
        try:
            return self.path(digest).read_bytes()
        except FileNotFoundError:
            raise NotFound(f"blob {digest} is not in {self.root}") from None

    def _exists(self, digest: str) -> bool:
        return self.path(digest).is_file()


class S3BlobStore(BlobStore):
    """Blobs as objects ``blobs/ab/abcdef...`` in one bucket of an S3-compatible server.
    S3 PUTs are atomic: an object is either absent or whole."""

    def __init__(self, client: Any, bucket: str, prefix: str = "blobs/") -> None:
        self.client = client
        self.bucket = bucket
        self.prefix = prefix

    @classmethod
    def from_settings(cls, settings: Settings) -> S3BlobStore:
        import boto3

        client = boto3.client(
            "s3",
            endpoint_url=settings.s3_endpoint_url,
            region_name=settings.s3_region,
            aws_access_key_id=settings.s3_access_key_id,
            aws_secret_access_key=settings.s3_secret_access_key,
        )
        return cls(client, settings.s3_bucket)

    def ensure_bucket(self) -> None:
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError:
            self.client.create_bucket(Bucket=self.bucket)

    def key(self, digest: str) -> str:
        return f"{self.prefix}{digest[:2]}/{digest}"

    def _write(self, digest: str, data: bytes) -> None:
        self.client.put_object(Bucket=self.bucket, Key=self.key(digest), Body=data)

    def _read(self, digest: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            return self.client.get_object(Bucket=self.bucket, Key=self.key(digest))["Body"].read()
        except ClientError as error:
            if error.response.get("Error", {}).get("Code") in {"NoSuchKey", "404"}:
                raise NotFound(f"blob {digest} is not in bucket {self.bucket}") from None
            raise

    def _exists(self, digest: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self.key(digest))
            return True
        except ClientError as error:
            if error.response.get("Error", {}).get("Code") in {"404", "NoSuchKey", "NotFound"}:
                return False
            raise


def open_blob_store(settings: Settings | None = None) -> BlobStore:
    """The process's blob store, from ``FOLDLOOP_BLOB_*`` settings."""
    from store.config import load_settings

    settings = settings or load_settings()
    if settings.blob_backend == "s3":
        s3 = S3BlobStore.from_settings(settings)
        s3.ensure_bucket()
        return s3
    return LocalBlobStore(settings.resolved_blob_dir())
