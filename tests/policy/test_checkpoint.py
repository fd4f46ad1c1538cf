import dataclasses
import hashlib
import json
import struct

import numpy as np
import pytest
import torch

from policy.checkpoint import (
    MAGIC,
    checkpoint_bytes,
    load_checkpoint,
    read_header,
    save_checkpoint,
)
from policy.config import PAPER, TINY
from policy.policy import Policy
from policy.types import Observation
from store.errors import InvalidInput


def test_file_and_bytes_round_trip_give_the_same_predictions(tiny_model, cloud, tmp_path):
    path = tmp_path / "ckpt.bin"
    digest = save_checkpoint(tiny_model, path, metadata={"steps": 12})
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    data = checkpoint_bytes(tiny_model, metadata={"steps": 12})
    header = read_header(data)
    assert header["config"] == TINY.to_dict() and header["code_version"] and header["metadata"] == {"steps": 12}
    before = Policy(tiny_model).predict(Observation(cloud), seed=1)
    for source in (path, data):
        ckpt = load_checkpoint(source, TINY)
        assert ckpt.metadata == {"steps": 12} and ckpt.config == TINY
        loaded = ckpt.model.state_dict()
        assert all(torch.equal(v, loaded[k]) for k, v in tiny_model.state_dict().items())
        # spconv's CPU scatter sums in no fixed order: equal up to float rounding
        after = Policy(ckpt.model).predict(Observation(cloud), seed=1)
        assert np.allclose(before.r_ca, after.r_ca, rtol=1e-3, atol=1e-6, equal_nan=True)
        # NOCS, not xyz: a candidate snaps to the nearest-NOCS point, which rounding may flip
        assert np.allclose(before.candidates_nocs, after.candidates_nocs, atol=1e-4)


def test_other_configuration_is_refused_by_name(tiny_model):
    data = checkpoint_bytes(tiny_model)
    with pytest.raises(InvalidInput, match="different UFONet configuration.*encoder_channels"):
        load_checkpoint(data, PAPER)
    with pytest.raises(InvalidInput, match="alignment_weight: checkpoint 0.3 vs requested 0.5"):
        load_checkpoint(data, dataclasses.replace(TINY, alignment_weight=0.5))


def test_corrupt_or_foreign_bytes_are_refused(tiny_model):
    data = bytearray(checkpoint_bytes(tiny_model))
    data[-10] ^= 0xFF
    with pytest.raises(InvalidInput, match="corrupt"):
        load_checkpoint(bytes(data))
    with pytest.raises(InvalidInput, match="bad magic"):
        load_checkpoint(b"PK\x03\x04 a zip file")


def test_a_checkpoint_of_an_older_format_is_refused_by_name():
    """Format 1 had two fold heads only and the R_CA weight on the other head: loading it would mislead."""
    header = json.dumps({"format": 1, "config": {}}).encode()
    with pytest.raises(InvalidInput, match="checkpoint format 1; this code reads 2"):
        load_checkpoint(MAGIC + struct.pack(">Q", len(header)) + header + b"weights")
