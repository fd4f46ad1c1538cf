"""Run one learner training in this process and SIGKILL it at a chosen moment, as a power cut or
the OOM killer would: ``python kill_harness.py DB_URL BLOB_DIR STATE_DIR train|publish``.

``train``: killed right after step 3 (its state was saved at step 2). ``publish``: killed after
the candidate row is written, before the gate's decision is applied."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import torch

import learner.daemon as daemon
from learner.train import train
from store.blobs import LocalBlobStore
from store.db import Database
from tests.learner.store_data import CATEGORY, KILL_TRAIN, LENIENT


def _die(*_args, **_kwargs) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def main() -> None:
    url, blob_dir, state_dir, when = sys.argv[1:]
    torch.set_num_threads(1)
    if when == "train":
        daemon.train = lambda *a, **k: train(*a, **k, on_step=lambda step, _: step == 3 and _die())
    else:
        daemon.publish_checkpoint = _die
    config = daemon.LearnerConfig(CATEGORY, min_new=1, train=KILL_TRAIN, tolerance=LENIENT,
                                  state_dir=Path(state_dir))
    daemon.train_once(Database(url), LocalBlobStore(Path(blob_dir)), config)
    raise SystemExit("the harness was not killed")


if __name__ == "__main__":
    main()
