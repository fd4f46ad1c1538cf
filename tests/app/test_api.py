"""The JSON API as a script sees it: bearer tokens, one sample at a time, every bad payload
refused with a 4xx JSON message and nothing written."""

import base64
import copy
import datetime as dt

import numpy as np
import pytest
from factories import make_accounts, make_samples
from sqlalchemy import event, func, select, update

from app import create_app
from store import questions
from store.accounts import create_token
from store.db import Database
from store.enums import LeaseStatus
from store.models import Annotation, Lease, Sample, User
from store.migrate import upgrade
from store.samples import load_arrays


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One database with 4 annotators and 14 samples of 4000 points, shared by this module's
    tests (each test leases its own samples), to keep password hashing and migrations out of
    every test."""
    folder = tmp_path_factory.mktemp("api")
    url = f"sqlite:///{folder / 'foldloop.db'}"
    upgrade(url)
    db = Database(url)
    config = {"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(folder / "blobs"),
              "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False, "GOLD_RATE": 0.0}
    app = create_app(config)
    accounts = make_accounts(db, annotators=4)
    samples = make_samples(db, app.extensions["foldloop.store"][1], 14, points=4000)
    tokens = {user.username: create_token(db, user.username, "test")[1]
              for user in [accounts.operator, *accounts.annotators]}
    yield {"db": db, "app": app, "config": config, "tokens": tokens, "samples": samples}
    db.dispose()


def headers(world, username):
    return {"Authorization": f"Bearer {world['tokens'][username]}"}


def lease(world, username):
    client = world["app"].test_client()
    response = client.post("/api/lease", headers=headers(world, username), json={})
    assert response.status_code == 200, response.get_json()
    return response.get_json()["lease"]


def fetch(world, username, grant, arrays="xyz,rgb"):
    response = world["app"].test_client().get(
        f"/api/sample?arrays={arrays}", headers={**headers(world, username), "X-Lease-Token": grant["token"]})
    assert response.status_code == 200, response.get_json()
    return response.get_json()


def decode(wire):
    data = base64.b64decode(wire["base64"])
    return np.frombuffer(data, dtype=np.dtype(wire["dtype"])).reshape(wire["shape"])


def fling_answer(sample, labels=None):
    questions = sample["comparisons"]
    labels = labels or ["first_better"] * len(questions)
    return {
        "action": "fling",
        "action_points": sample["suggested_points"]["fling"],
        "comparisons": [{"first": q["first"], "second": q["second"], "label": label,
                         "shown_first": q["shown_first"], "source": "ranking"}
                        for q, label in zip(questions, labels)],
        "best_vs_all": True,
        "seconds_spent": 12.5,
    }


def submit(world, username, grant, annotation, key="k1"):
    return world["app"].test_client().post(
        "/api/submit", headers=headers(world, username),
        json={"token": grant["token"], "idempotency_key": key, "annotation": annotation})


def annotation_count(world):
    with world["db"].session() as session:
        return session.scalar(select(func.count(Annotation.id)))


def test_whoami_names_the_token_user(world):
    response = world["app"].test_client().get("/api/whoami", headers=headers(world, "annotator0"))
    assert response.get_json() == {"id": response.get_json()["id"], "username": "annotator0", "role": "annotator"}


def test_each_request_checks_out_one_database_connection(world):
    """A request's sessions (its token, its lease, its work) share one pooled connection:
    one checkout, so one pre-ping, per request instead of one per session."""
    checkouts: list[tuple] = []
    engine = world["app"].extensions["foldloop.store"][0].engine

    def count(*args: object) -> None:
        checkouts.append(args)

    event.listen(engine, "checkout", count)
    try:
        grant = lease(world, "annotator3")
        after_lease = len(checkouts)
        sample = fetch(world, "annotator3", grant, arrays="")
        after_sample = len(checkouts)
        assert submit(world, "annotator3", grant, fling_answer(sample), key="one-connection").status_code == 200
    finally:
        event.remove(engine, "checkout", count)
    assert (after_lease, after_sample, len(checkouts)) == (1, 2, 3)


def test_sample_payload_carries_the_cloud_at_float16_and_stable_questions(world):
    grant = lease(world, "annotator0")
    sample = fetch(world, "annotator0", grant)
    with world["db"].session() as session:
        row = session.get(Sample, grant["sample_id"])
    stored = load_arrays(world["app"].extensions["foldloop.store"][1], row, ["xyz", "rgb"])
    xyz = decode(sample["arrays"]["xyz"])
    assert xyz.dtype == np.float16 and xyz.shape == (4000, 3)
    assert np.abs(xyz.astype(np.float32) - stored["xyz"]).max() < 1e-3
    assert (decode(sample["arrays"]["rgb"]) == stored["rgb"]).all()
    assert len(sample["comparisons"]) == 16
    assert fetch(world, "annotator0", grant, arrays="")["comparisons"] == sample["comparisons"]
    assert fetch(world, "annotator0", grant, arrays="")["arrays"] == {}
    best = row.prediction["best_pair"]
    assert sample["suggested_points"]["fling"] == [row.prediction["candidates_xyz"][i] for i in best]
    assert sample["suggested_points"]["fold1"] == [*row.prediction["fold1_pick"], *row.prediction["fold1_place"]]


def test_fling_submission_expands_best_vs_all_and_is_idempotent(world):
    grant = lease(world, "annotator1")
    sample = fetch(world, "annotator1", grant, arrays="")
    labels = ["first_better", "second_better", "equal", "cant_tell"] * 4
    response = submit(world, "annotator1", grant, fling_answer(sample, labels), key="fling-1")
    assert response.status_code == 200, response.get_json()
    first = response.get_json()
    again = submit(world, "annotator1", grant, fling_answer(sample, labels), key="fling-1").get_json()
    assert again["annotation_id"] == first["annotation_id"] and again["repeated"] is True
    with world["db"].session() as session:
        stored = session.scalars(select(Annotation).where(Annotation.sample_id == grant["sample_id"])).all()
        row = session.get(Sample, grant["sample_id"])
    assert len(stored) == 1
    ranking = [c for c in stored[0].comparisons if c["source"] == "ranking"]
    wins = [c for c in stored[0].comparisons if c["source"] == "best_vs_all"]
    assert [c["label"] for c in ranking] == labels
    assert [c["shown_first"] for c in ranking] == [q["shown_first"] for q in sample["comparisons"]]
    assert len(wins) == len(questions.ranked_pairs(row.prediction))
    assert all(c["label"] == "first_better" and c["first"]["xyz"] == sample["suggested_points"]["fling"] for c in wins)
    assert stored[0].best_vs_all is True and stored[0].seconds_spent == 12.5


def _bad(sample, kind):
    answer = copy.deepcopy(fling_answer(sample))
    if kind == "unknown candidate":
        answer["comparisons"][0]["first"]["candidates"] = [0, 99]
    elif kind == "wrong point count":
        answer["action_points"] = answer["action_points"][:1]
    elif kind == "label outside the set":
        answer["comparisons"][0]["label"] = "first_much_better"
    elif kind == "point off the cloud":
        answer["action_points"] = [[3.0, 3.0, 0.0], answer["action_points"][1]]
    elif kind == "moved candidate":
        answer["comparisons"][0]["first"]["xyz"][0] = [0.9, 0.9, 0.0]
    elif kind == "client-made best_vs_all":
        answer["comparisons"][0]["source"] = "best_vs_all"
    elif kind == "fold with comparisons":
        answer = {**answer, "action": "fold1", "best_vs_all": None,
                  "action_points": sample["suggested_points"]["fold1"]}
    return answer


@pytest.mark.parametrize("kind", ["unknown candidate", "wrong point count", "label outside the set",
                                  "point off the cloud", "moved candidate", "client-made best_vs_all",
                                  "fold with comparisons"])
def test_bad_answers_get_422_and_nothing_is_written(world, kind):
    grant = lease(world, "annotator2")
    sample = fetch(world, "annotator2", grant, arrays="")
    before = annotation_count(world)
    response = submit(world, "annotator2", grant, _bad(sample, kind), key=f"bad-{kind}")
    assert response.status_code == 422 and response.is_json, response.get_json()
    assert "error" in response.get_json()
    assert annotation_count(world) == before
    # the lease survived the refusal: the corrected answer goes through
    assert submit(world, "annotator2", grant, fling_answer(sample), key=f"good-{kind}").status_code == 200


def test_nan_and_non_json_are_refused(world):
    grant = lease(world, "annotator3")
    client = world["app"].test_client()
    body = ('{"token": "%s", "idempotency_key": "nan", "annotation": {"action": "fling", '
            '"action_points": [[NaN, 0, 0], [0.1, 0.1, 0]]}}') % grant["token"]
    response = client.post("/api/submit", headers={**headers(world, "annotator3"), "Content-Type": "application/json"},
                           data=body)
    assert response.status_code == 422 and "non-finite" in response.get_json()["error"]
    response = client.post("/api/submit", headers=headers(world, "annotator3"), data="not json")
    assert response.status_code == 422 and response.is_json
    client.post("/api/skip", headers=headers(world, "annotator3"), json={"token": grant["token"]})


def test_expired_and_foreign_leases_get_409(world):
    grant = lease(world, "annotator3")
    sample = fetch(world, "annotator3", grant, arrays="")
    foreign = submit(world, "annotator0", grant, fling_answer(sample), key="foreign")
    assert foreign.status_code == 409 and "another annotator" in foreign.get_json()["error"]
    with world["db"].transaction() as session:
        session.execute(update(Lease).where(Lease.id == grant["lease_id"])
                        .values(expires_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=1)))
    expired = submit(world, "annotator3", grant, fling_answer(sample), key="late")
    assert expired.status_code == 409 and "expired" in expired.get_json()["error"]
    heartbeat = world["app"].test_client().post("/api/heartbeat", headers=headers(world, "annotator3"),
                                               json={"token": grant["token"]})
    assert heartbeat.status_code == 409
    assert world["app"].test_client().get(
        "/api/sample", headers={**headers(world, "annotator3"), "X-Lease-Token": "nope"}).status_code == 409


def test_heartbeat_extends_and_skip_returns_the_sample(world):
    grant = lease(world, "annotator0")
    client = world["app"].test_client()
    renewed = client.post("/api/heartbeat", headers=headers(world, "annotator0"), json={"token": grant["token"]})
    assert dt.datetime.fromisoformat(renewed.get_json()["expires_at"]) >= dt.datetime.fromisoformat(grant["expires_at"])
    skipped = client.post("/api/skip", headers=headers(world, "annotator0"), json={"token": grant["token"]})
    assert skipped.get_json() == {"sample_id": grant["sample_id"], "reason": None}  # given back, not a skip
    with world["db"].session() as session:
        lease_row = session.get(Lease, grant["lease_id"])
        row = session.get(Sample, grant["sample_id"])
    assert lease_row.status is LeaseStatus.released and row.leases_live == 0


def test_operators_cannot_annotate(world):
    response = world["app"].test_client().post("/api/lease", headers=headers(world, "operator"), json={})
    assert response.status_code == 403 and response.is_json


def test_queue_order_and_gold_rate_come_from_the_settings(world):
    with world["db"].session() as session:
        free = session.scalars(select(Sample).where(Sample.leases_live == 0, Sample.annotations_done == 0)).all()
    most_uncertain = max(free, key=lambda row: row.uncertainty)
    uncertain_app = create_app({**world["config"], "QUEUE_ORDER": "uncertain"})
    grant = uncertain_app.test_client().post("/api/lease", headers=headers(world, "annotator1"), json={}).get_json()
    assert grant["lease"]["sample_id"] == most_uncertain.id
    gold = min(free, key=lambda row: row.uncertainty)
    with world["db"].transaction() as session:
        session.execute(update(Sample).where(Sample.id == gold.id).values(is_gold=True))
    gold_app = create_app({**world["config"], "GOLD_RATE": 1.0})
    grant = gold_app.test_client().post("/api/lease", headers=headers(world, "annotator1"), json={}).get_json()
    assert grant["lease"]["sample_id"] == gold.id
    with world["db"].session() as session:  # the backlog by hand: open, not gold, not answered by annotator1
        user_id = session.scalar(select(User.id).where(User.username == "annotator1"))
        answered = set(session.scalars(select(Annotation.sample_id).where(Annotation.user_id == user_id)))
        rows = session.scalars(select(Sample)).all()
        midnight = dt.datetime.combine(dt.datetime.now(dt.timezone.utc).date(), dt.time(), tzinfo=dt.timezone.utc)
        done_today = session.scalar(select(func.count(Annotation.id)).where(Annotation.user_id == user_id,
                                                                           Annotation.created_at >= midnight))
    waiting = [r for r in rows if not r.is_gold and r.annotations_done < r.annotations_needed and r.id not in answered]
    assert 0 < len(waiting) < len(rows)
    assert grant["progress"] == {"queue": len(waiting), "done_today": done_today}


def test_a_sample_request_measures_its_suggested_points_against_a_share_of_the_cloud(world, monkeypatch):
    """Issue 29 item 7: /api/sample offers only the model's points the store accepts, and
    checked each of them (18 for a fling sample) against every point of the cloud on every
    request. On the cloth they now cost a sixteenth of that; the offer is the same."""
    import app.api as api
    from factories import CountedCloud

    grant = lease(world, "annotator3")
    plain = fetch(world, "annotator3", grant)
    real = api.load_arrays
    clouds = []

    def counted(blobs, row, names):
        arrays = real(blobs, row, names)
        clouds.append(arrays["xyz"])
        return {**arrays, "xyz": arrays["xyz"].view(CountedCloud)}

    monkeypatch.setattr(api, "load_arrays", counted)
    CountedCloud.touched = 0
    world["app"].extensions.pop("foldloop.sample_payloads")  # built again, not taken from the first fetch
    again = fetch(world, "annotator3", grant)
    assert again["suggested_points"] == plain["suggested_points"] and not again["withheld_points"]
    points = sum(len(value) for value in again["suggested_points"].values())
    assert points >= 18
    assert CountedCloud.touched <= 0.1 * points * clouds[0].size, (CountedCloud.touched, points * clouds[0].size)


def test_a_samples_payload_and_cloud_are_built_once_for_every_request_that_needs_them(world, monkeypatch):
    """Issue 32: a cycle decoded the same cloud for the lease's view, the fetch, each check and
    the submit. The lease-independent payload is built once per sample (each lease still gets
    its own comparisons), and the cloud is decoded once for every later use."""
    import app.api as api

    built = []
    real = api._sample_payload
    monkeypatch.setattr(api, "_sample_payload", lambda row, wanted: built.append(row.id) or real(row, wanted))
    grant = lease(world, "annotator2")
    first = fetch(world, "annotator2", grant)
    again = fetch(world, "annotator2", grant)
    assert built == [grant["sample_id"]] and again == first
    decoded = []
    blobs = world["app"].extensions["foldloop.store"][1]
    real_get = blobs.get_array
    monkeypatch.setattr(blobs, "get_array", lambda digest: decoded.append(digest) or real_get(digest))
    check = world["app"].test_client().post("/api/check", headers=headers(world, "annotator2"), json={
        "token": grant["token"], "action": "fling", "points": first["suggested_points"]["fling"]})
    assert check.status_code == 200 and check.get_json()["refusal"] is None
    assert submit(world, "annotator2", grant, fling_answer(first), key="built-once").status_code == 200
    assert decoded == [], "the cloud was decoded again"
