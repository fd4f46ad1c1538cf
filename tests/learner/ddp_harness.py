"""One rank of a data-parallel training run, started by ``torchrun --nproc-per-node 2``:
``ddp_harness.py DB_URL BLOB_DIR OUT_DIR``. Trains a few hybrid steps on the store's data with
two CPU processes (gloo) and writes this rank's final weights' sha256 and the samples it saw."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import torch

from learner.datasets import DemonstrationDataset, FeedbackDataset, SplitRule, demo_records, feedback_records
from learner.train import make_fabric, train
from policy.ufonet import UFONet
from store.blobs import LocalBlobStore
from store.db import Database
from tests.learner.store_data import CATEGORY, CONFIG, KILL_TRAIN


def main() -> None:
    url, blob_dir, out = sys.argv[1:]
    torch.set_num_threads(1)
    db, blobs = Database(url), LocalBlobStore(Path(blob_dir))
    rule = SplitRule(holdout_every=1000)
    demo = DemonstrationDataset(demo_records(db, CATEGORY, rule)["train"], blobs, CONFIG)
    feedback = FeedbackDataset(feedback_records(db, CATEGORY, rule)["train"], blobs, CONFIG)
    config = dataclasses.replace(KILL_TRAIN, max_steps=3, devices=2, save_every=0)
    fabric = make_fabric(config)
    fabric.launch()
    torch.manual_seed(fabric.global_rank)  # different initial weights: DDP must make them one
    model = UFONet(CONFIG)
    result = train(fabric, model, demo, feedback, config)
    weights = b"".join(v.detach().cpu().numpy().tobytes() for v in model.state_dict().values())
    Path(out, f"rank{fabric.global_rank}.json").write_text(json.dumps({
        "sha256": hashlib.sha256(weights).hexdigest(), "steps": result.steps, "world_size": fabric.world_size}))


if __name__ == "__main__":
    main()
