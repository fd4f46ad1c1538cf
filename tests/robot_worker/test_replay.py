"""The replay backend and the real-frame segmentation it uses: a synthetic table-top frame with
clutter, a folder of frames, and an MCAP export replayed through the worker."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mocks.mock_rig import MockRig, publish_tiny, start, synthetic_frame, write_frames
from sqlalchemy import select

from export.mcap_writer import ExportFilters, write_export
from factories import make_garment
from robot_worker.episode import EpisodeConfig
from robot_worker.replay import ReplayRig, load_recordings
from robot_worker.rig import Rig, RigStopped
from robot_worker.segment import segment_garment
from robot_worker.worker import Worker, WorkerConfig
from store.enums import Backend, EpisodeStatus
from store.models import Episode, Sample


def test_segmentation_keeps_the_garment_and_drops_the_table_and_the_clutter():
    rgb, depth, intrinsics, extrinsics, truth = synthetic_frame(seed=1)
    mask = segment_garment(rgb, depth, intrinsics, extrinsics)
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.95, iou
    box_pixels = (~truth) & (np.abs(rgb[..., 1].astype(int) - 170) < 30)
    assert box_pixels.sum() > 500 and not (mask & box_pixels).any()  # the box is seen, and dropped


def test_a_frame_folder_replays_in_order_and_then_stops(tmp_path):
    write_frames(tmp_path / "run", 2, masks=False)  # no masks: the segmenter makes them
    load_recordings.cache_clear()
    rig = ReplayRig.open(tmp_path / "run", 0)
    assert isinstance(rig, Rig) and isinstance(MockRig(), Rig)  # both implement the protocol
    rig.reset("random_lift")
    first = rig.observe()
    assert first.points_nocs is None and len(first.points_xyz) == first.mask.sum() > 1000
    assert np.abs(first.points_xyz[:, 2]).max() < 0.05  # back-projected onto the garment, world frame
    assert rig.fling(first.points_xyz[0], first.points_xyz[1]).ok and rig.metrics() is None
    assert rig.observe().points_xyz[:, 0].mean() > first.points_xyz[:, 0].mean() + 0.01  # the next frame
    rig.drag(*first.points_xyz[:4])
    with pytest.raises(RigStopped, match="ends after 2 frames"):
        rig.observe()


def test_an_mcap_export_replays_through_the_worker(db, blobs, tmp_path):
    """Samples logged from a mock rig, exported to MCAP, replayed by a replay worker: the new
    round's samples hold the recorded frames and what the policy would have done."""
    garment = make_garment(db)
    publish_tiny(db, blobs)
    recorded_round = start(db, garment, episodes=1)
    config = WorkerConfig(backend=Backend.sim, worker_id="rec", once=True, heartbeat_seconds=0.2,
                          episode=EpisodeConfig(max_steps=2, max_unfold_steps=1))
    Worker(db, blobs, config, make_rig=lambda _claim: MockRig(seed=4)).run()
    export = tmp_path / "run.mcap"
    with export.open("wb") as out:
        write_export(db, blobs, out, ExportFilters(round_id=recorded_round.id))
    load_recordings.cache_clear()
    replay_round = start(db, garment, episodes=1, backend=Backend.replay)
    Worker(db, blobs, dataclasses.replace(config, backend=Backend.replay, worker_id="replay",
                                          replay_source=export)).run()
    with db.session() as session:
        (episode,) = session.scalars(select(Episode).where(Episode.round_id == replay_round.id))
        replayed = list(session.scalars(select(Sample).where(Sample.episode_id == episode.id).order_by(Sample.step)))
        recorded = list(session.scalars(select(Sample).join(Episode).where(Episode.round_id == recorded_round.id)
                                        .order_by(Sample.step)))
    assert episode.status in (EpisodeStatus.succeeded, EpisodeStatus.failed) and episode.worker_id == "replay"
    assert len(replayed) == len(recorded) >= 2
    for old, new in zip(recorded, replayed):
        assert np.array_equal(blobs.get_array(old.blobs["xyz"]), blobs.get_array(new.blobs["xyz"]))
        assert new.prediction is not None and new.metrics_before == old.metrics_before
