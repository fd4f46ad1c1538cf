"""Data parallelism from the same training code: two CPU processes (gloo) under torchrun."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.learner.store_data import make_demonstrations, make_feedback, run_python

HARNESS = Path(__file__).with_name("ddp_harness.py")


@pytest.mark.slow
def test_two_process_ddp_on_cpu_ends_with_identical_weights(db, blobs, annotators, tmp_path):
    make_demonstrations(db, blobs, episodes=2)
    make_feedback(db, blobs, annotators[0], samples=4)
    done = run_python(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", str(HARNESS),
                       db.url, str(blobs.root), str(tmp_path)])
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2] and [r["steps"] for r in ranks] == [3, 3]
    assert ranks[0]["sha256"] == ranks[1]["sha256"]
