"""The dashboard's plots and JSON, on SQLite and PostgreSQL: every feature that reads the store
is tested on both databases (issue 29)."""

import pytest
from factories import make_samples

from app.dashboard import PLOTS
from store.accounts import create_token
from store.enums import EpisodeStatus
from store.leasing import lease_next_sample, submit_annotation
from store.rounds import finish_episode



@pytest.fixture
def db(any_db):
    """This module's app, accounts and samples on both databases (tests/app/conftest.py builds
    them on ``db``)."""
    return any_db


# each plot and what it says while the database holds nothing for it
EMPTY = {"rounds": b"no finished episodes yet", "checkpoints": b"no finished episodes yet",
         "annotations": b"no annotations in the last 48 hours", "throughput": b"no annotations in the last 7 days",
         "learning-losses": b"no checkpoint trained by the learner yet",
         "learning-scores": b"no checkpoint trained by the learner yet"}


def test_plots_without_data_say_so(client, auth, accounts):
    auth.login("operator")
    page = client.get("/dashboard/").data
    assert set(EMPTY) == set(PLOTS)  # a new plot is tested here too
    for name, message in EMPTY.items():
        assert f"/dashboard/plots/{name}.svg".encode() in page
        response = client.get(f"/dashboard/plots/{name}.svg")
        assert response.status_code == 200 and response.mimetype == "image/svg+xml"
        assert b"<svg" in response.data and message in response.data, name
    assert client.get("/dashboard/plots/nothing.svg").status_code == 404


def test_plots_and_json_show_what_the_database_holds(client, auth, accounts, db, app_blobs):
    samples = make_samples(db, app_blobs, 2, points=200)
    finish_episode(db, samples[0].episode_id, "sim-0", status=EpisodeStatus.succeeded, success=True,
                   final_coverage=0.8, final_iou=0.7, steps=2, checkpoint_version=None)
    for key, annotator in enumerate(accounts.annotators):
        grant = lease_next_sample(db, annotator.id)
        submit_annotation(db, app_blobs, grant.token, annotator.id, {"action": "done", "seconds_spent": 12.0 + key}, f"k{key}")
    _, token = create_token(db, "admin", "script")
    data = client.get("/dashboard/", headers={"Accept": "application/json", "Authorization": f"Bearer {token}"}).get_json()
    assert data["rounds"] == [{"label": "round 1", "episodes": 1, "coverage": 0.8, "success_rate": 1.0}]
    assert data["checkpoints"][0]["label"] == "none"
    assert sum(hour["annotations"] for hour in data["annotations_per_hour"]) == 2
    assert data["throughput"] == [{"username": "annotator0", "annotations": 1, "median_seconds": 12.0},
                                  {"username": "annotator1", "annotations": 1, "median_seconds": 13.0}]
    auth.login("operator")
    rounds = client.get("/dashboard/plots/rounds.svg").data
    assert b"round 1" in rounds and b"n=1" in rounds and b"success rate" in rounds
    throughput = client.get("/dashboard/plots/throughput.svg").data
    assert b"annotator1" in throughput and b"median 13 s" in throughput
    assert b"no annotations" not in client.get("/dashboard/plots/annotations.svg").data
