"""Logging samples: arrays first, then the row; a retried step is not duplicated."""

from __future__ import annotations

import numpy as np
import pytest
from factories import make_samples

from store.enums import ActionType
from store.errors import NotFound
from store.samples import SampleFields, load_arrays, log_sample


def test_arrays_round_trip_through_the_store(any_db, blobs):
    (sample,) = make_samples(any_db, blobs, 1, points=1000)
    arrays = load_arrays(blobs, sample)
    assert arrays["xyz"].dtype == np.float32 and arrays["xyz"].shape == (1000, 3)
    assert arrays["rgb"].dtype == np.uint8 and arrays["mask"].dtype == bool
    with pytest.raises(NotFound, match="no array named nocs"):
        load_arrays(blobs, sample, ["nocs"])


def test_logging_the_same_step_twice_returns_the_first_row(any_db, blobs):
    (sample,) = make_samples(any_db, blobs, 1, points=100)
    xyz = np.zeros((10, 3), np.float32)
    again = log_sample(any_db, blobs, sample.episode_id, 0, {"xyz": xyz}, SampleFields(action_type=ActionType.drag))
    assert again.id == sample.id and again.action_type is ActionType.fling


def test_a_sample_for_a_missing_episode_is_refused(any_db, blobs):
    with pytest.raises(NotFound, match="no episode 42"):
        log_sample(any_db, blobs, 42, 0, {}, SampleFields())
