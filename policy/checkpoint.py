"""The one checkpoint format: weights + config + code version + sha256, as a file or as bytes.

Layout: ``MAGIC``, an 8-byte big-endian header length, a UTF-8 JSON header (format, config,
code_version, weights_sha256, weights_size, caller's metadata), then the weights (``torch.save`` of
the state dict, read back with ``weights_only=True``). The header is readable without torch and the
sha256 catches truncated or altered blobs before torch sees them.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from policy.config import UFONetConfig
from policy.ufonet import UFONet
from store.blobs import sha256_hex
from store.errors import InvalidInput
from store.version import __version__

MAGIC = b"FOLDLOOP-UFONET\n"
# 2: the points head predicts drag and pick-and-place points beside fold1/fold2, R_CA's weight is
# alignment_weight (it weighted the other head in 1), and the backbone is spconv only. A format-1
# checkpoint would load into the wrong heads, so it is refused by name instead.
FORMAT_VERSION = 2
_LENGTH = struct.Struct(">Q")


def code_version() -> str:
    """The installed foldloop version (``store.version``): recorded so a checkpoint says which code trained it."""
    return __version__


@dataclass(frozen=True)
class Checkpoint:
    model: UFONet
    config: UFONetConfig
    code_version: str
    weights_sha256: str
    metadata: dict[str, Any]


def checkpoint_bytes(model: UFONet, metadata: dict[str, Any] | None = None) -> bytes:
    """Serialise ``model`` (its config included) with JSON-safe ``metadata`` (steps, data ids...)."""
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, buf)
    weights = buf.getvalue()
    header = json.dumps({
        "format": FORMAT_VERSION, "config": model.config.to_dict(), "code_version": code_version(),
        "weights_sha256": sha256_hex(weights), "weights_size": len(weights),
        "metadata": metadata or {},
    }, sort_keys=True).encode()
    return MAGIC + _LENGTH.pack(len(header)) + header + weights


def save_checkpoint(model: UFONet, path: str | Path, metadata: dict[str, Any] | None = None) -> str:
    """Write the checkpoint to ``path``; returns the sha256 of the whole file (its blob address)."""
    data = checkpoint_bytes(model, metadata)
    Path(path).write_bytes(data)
    return sha256_hex(data)


def read_header(data: bytes) -> dict[str, Any]:
    """The JSON header of checkpoint bytes, checked for magic and format version."""
    if not data.startswith(MAGIC) or len(data) < len(MAGIC) + _LENGTH.size:
        raise InvalidInput("not a FoldLoop UFONet checkpoint (bad magic bytes)")
    (size,) = _LENGTH.unpack_from(data, len(MAGIC))
    start = len(MAGIC) + _LENGTH.size
    try:
        header = json.loads(data[start : start + size])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InvalidInput(f"checkpoint header is not valid JSON: {e}") from None
    if header.get("format") != FORMAT_VERSION:
        raise InvalidInput(f"checkpoint format {header.get('format')!r}; this code reads {FORMAT_VERSION}")
    header["_weights_offset"] = start + size
    return header


def load_checkpoint(source: str | Path | bytes, config: UFONetConfig | None = None) -> Checkpoint:
    """Rebuild the model from a checkpoint file or its bytes, in eval mode.

    Args:
        config: the configuration the caller expects; when given and the checkpoint was trained
            with another, ``InvalidInput`` names every differing field.
    """
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    header = read_header(data)
    weights = data[header["_weights_offset"]:]
    digest = sha256_hex(weights)
    if len(weights) != header["weights_size"] or digest != header["weights_sha256"]:
        raise InvalidInput(f"checkpoint weights are corrupt: sha256 {digest}, header says "
                           f"{header['weights_sha256']}")
    stored = UFONetConfig.from_dict(header["config"])
    if config is not None and config != stored:
        diff = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}"
                         for k, (a, b) in stored.differences(config).items())
        raise InvalidInput(f"checkpoint was trained with a different UFONet configuration ({diff})")
    model = UFONet(stored)
    model.load_state_dict(torch.load(io.BytesIO(weights), weights_only=True))
    model.eval()
    return Checkpoint(model, stored, header["code_version"], digest, header["metadata"])
