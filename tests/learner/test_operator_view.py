"""What the operator sees of the learner: the checkpoints page's training and gate columns, its
"train now" button, and the dashboard's learning curves."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app import create_app
from factories import PASSWORD
from learner.daemon import LearnerConfig, due, train_once
from learner.evaluation import GateTolerance
from store.models import AuditEvent
from tests.learner.store_data import CATEGORY, KILL_TRAIN, make_demonstrations, make_feedback, publish_untrained

JSON = {"Accept": "application/json"}


@pytest.fixture
def client(db, blobs, annotators):
    app = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(blobs.root),
                      "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})
    client = app.test_client()
    client.post("/auth/login", data={"username": "operator", "password": PASSWORD})
    return client


def test_train_now_needs_a_current_checkpoint(client, db):
    refused = client.post(f"/checkpoints/train-now/{CATEGORY.value}", headers=JSON)
    assert refused.status_code == 409 and "foldloop pretrain" in refused.get_json()["error"]
    assert client.post("/checkpoints/train-now/trousers").status_code == 404


def test_the_pages_show_what_the_learner_did(client, db, blobs, annotators, tmp_path):
    make_demonstrations(db, blobs, episodes=3)
    make_feedback(db, blobs, annotators[0], samples=3, episodes=2)
    publish_untrained(db, blobs)
    config = LearnerConfig(CATEGORY, min_new=100, train=KILL_TRAIN, state_dir=tmp_path,
                           tolerance=GateTolerance(accuracy=1.0, demo_loss_fraction=100.0))
    assert due(db, config) is None
    assert client.post(f"/checkpoints/train-now/{CATEGORY.value}").status_code == 302
    assert "train now" in due(db, config)
    with db.session() as session:
        event = session.scalar(select(AuditEvent).where(AuditEvent.action == "checkpoint.train_now"))
    assert event.actor == "operator" and event.details["category"] == CATEGORY.value
    outcome = train_once(db, blobs, config)
    page = client.get("/checkpoints/").get_data(as_text=True)
    assert "Train now" in page and "data up to annotation" in page and "preference acc." in page
    assert "(parent " in page and "<strong>publish</strong>" in page
    assert f"v{outcome.version}" in page
    losses = client.get("/dashboard/plots/learning-losses.svg").get_data(as_text=True)
    scores = client.get("/dashboard/plots/learning-scores.svg").get_data(as_text=True)
    assert "feedback/preference" in losses and "annotations used" in losses
    assert "preference accuracy" in scores and f"v{outcome.version}" in scores
    learning = client.get("/dashboard/", headers=JSON).get_json()["learning"]
    assert [p["version"] for p in learning] == [outcome.version]  # v1 was not trained by the learner
    # six annotations, three of them on the held-out episode (id 4 with the default 1 in 5)
    assert learning[0]["annotations"] == 3 and "feedback/total" in learning[0]["losses"]
