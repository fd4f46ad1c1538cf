"""Fixtures of the learner's tests (the hand-made store contents are in ``store_data``)."""

from __future__ import annotations

import pytest
import torch
from factories import make_accounts

from store.db import Database


@pytest.fixture(autouse=True)
def one_thread() -> None:
    """The machine is shared: torch on one thread (also makes timings comparable)."""
    torch.set_num_threads(1)


@pytest.fixture
def annotators(db: Database) -> list[int]:
    return [user.id for user in make_accounts(db, annotators=3).annotators]
