"""The console starts rounds on a lab's rig (issue 30): the round-start form offers the ``rig``
backend, a checkpoint round on it is created, the expert is refused on it in words, and while
no rig worker is alive the console says how to start one."""

from __future__ import annotations

from factories import make_garment
from sqlalchemy import select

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
