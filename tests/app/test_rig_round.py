"""The console starts rounds on a lab's rig (issue 30): the round-start form offers the ``rig``
backend, a checkpoint round on it is created, the expert is refused on it in words, and while
no rig worker is alive the console says how to start one."""

from __future__ import annotations

import pytest
from factories import make_garment
from mocks.lab_rigs import calibration_file
from mocks.mock_rig import publish_tiny, start
from sqlalchemy import select

from robot_worker.episode import EpisodeConfig
from robot_worker.worker import Worker, WorkerConfig

from store.checkpoints import add_checkpoint, publish_checkpoint
from store.enums import Backend, GarmentCategory, RoundPolicy
from store.models import CollectionRound


def _form(garment, **change) -> dict:
    return {"category": "long_sleeve", "garment_ids": [str(garment.id)], "episodes": "2", "checkpoint": "latest",
            "exploration_rate": "0.05", "backend": "rig", "policy": "checkpoint", **change}


def test_the_console_starts_a_checkpoint_round_on_a_rig(client, auth, accounts, db, app_blobs):
    garment = make_garment(db)
    version = add_checkpoint(db, app_blobs, b"weights", category=GarmentCategory.long_sleeve, config_name="tiny",
                             parent_version=None, training_summary={}, validation_metrics={}).version
    publish_checkpoint(db, version, actor="test")
    auth.login("operator")
    assert b'<option value="rig"' in client.get("/operate/").data
    expert = client.post("/operate/rounds", data=_form(garment, policy="expert"))
    assert expert.status_code == 422
    assert b"reads the simulator&#39;s ground truth, which a lab&#39;s rig has none of" in expert.data
    started = client.post("/operate/rounds", data=_form(garment))
    assert started.status_code == 302
    with db.session() as session:
        created = session.scalars(select(CollectionRound)).one()
    assert created.backend is Backend.rig and created.policy is RoundPolicy.checkpoint
    detail = client.get(started.headers["Location"])
    assert b"foldloop worker --backend rig --rig MODULE:FACTORY" in detail.data  # no rig worker is alive yet


@pytest.mark.slow
def test_a_sample_of_a_lab_rig_is_annotated_through_the_api(client, auth, accounts, db, app_blobs, tmp_path):
    """Logged by a rig worker on the example lab rig (no NOCS, no metrics), leased, fetched and
    answered with the model's suggested points, as an annotator's page does."""
    publish_tiny(db, app_blobs)
    start(db, make_garment(db), episodes=1, backend=Backend.rig)
    config = WorkerConfig(backend=Backend.rig, rig="mocks.lab_rigs:coarse", calibration=calibration_file(tmp_path),
                          worker_id="lab-1", once=True, episode=EpisodeConfig(max_steps=1, max_unfold_steps=1))
    Worker(db, app_blobs, config).run()
    auth.login("annotator0")
    grant = client.post("/api/lease", json={}).get_json()["lease"]
    sample = client.get("/api/sample", headers={"X-Lease-Token": grant["token"]}).get_json()
    assert sample["sample_id"] == grant["sample_id"] and "fling" in sample["suggested_points"]
    answer = {"action": "fling", "action_points": sample["suggested_points"]["fling"], "best_vs_all": False}
    response = client.post("/api/submit", json={"token": grant["token"], "idempotency_key": "k", "annotation": answer})
    assert response.status_code == 200, response.get_json()
