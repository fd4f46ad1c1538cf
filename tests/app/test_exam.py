import re

from factories import make_samples
from sqlalchemy import select

from store.accounts import create_token
from store.leasing import lease_next_sample, submit_annotation
from store.models import Sample

JSON = {"Accept": "application/json"}
FLING = {"action": "fling", "action_points": [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]], "seconds_spent": 30.0}


def _answer(db, blobs, user, payload, key, gold_rate=0.0):
    grant = lease_next_sample(db, user.id, gold_rate=gold_rate)
    return submit_annotation(db, blobs, grant.token, user.id, payload, key)


def _sample(db, sample_id):
    with db.session() as session:
        return session.get(Sample, sample_id)


def test_admin_marks_gold_from_the_page_and_sees_flagged_annotators(client, auth, accounts, db, app_blobs):
    make_samples(db, app_blobs, 2, points=200)
    reference = _answer(db, app_blobs, accounts.admin, FLING, "ref")
    auth.login("admin")
    page = client.get("/exam/").data
    assert f'name="annotation_id" value="{reference.id}"'.encode() in page  # offered as a reference
    response = client.post("/exam/gold", data={"sample_id": reference.sample_id, "annotation_id": reference.id},
                           follow_redirects=True)
    assert f"Sample {reference.sample_id} is gold".encode() in response.data
    assert _sample(db, reference.sample_id).gold_annotation_id == reference.id
    good, bad = accounts.annotators
    _answer(db, app_blobs, good, {**FLING, "action_points": [[0.0, 0.01, 0.0], [0.2, 0.0, 0.0]]}, "g", gold_rate=1.0)
    _answer(db, app_blobs, bad, {"action": "done", "seconds_spent": 4.0}, "b", gold_rate=1.0)
    page = client.get("/exam/").data.decode()
    assert "annotation %d by admin (fling)" % reference.id in page
    assert re.search(r"<td>\d{4}-\d\d-\d\d \d\d:\d\d UTC</td>", page)  # when, as people read it, not ISO
    assert "gold action accuracy 0% &lt; 80%" in page  # annotator1 answered "done" to a fling
    assert "0.5 cm" in page  # annotator0's mean point error
    assert "min action accuracy" in page
    # the threshold is a setting, and the page can try another value
    lenient = client.get("/exam/?min_action_accuracy=0", headers=JSON).get_json()
    assert all(row["flags"] == [] for row in lenient["annotators"])
    assert client.get("/exam/?min_kappa=lots").status_code == 422
    response = client.post(f"/exam/gold/{reference.sample_id}/unmark", follow_redirects=True)
    assert b"is no longer gold" in response.data and not _sample(db, reference.sample_id).is_gold


def test_bad_gold_and_overlap_requests_say_why_and_change_nothing(client, auth, accounts, db, app_blobs):
    samples = make_samples(db, app_blobs, 4, points=200)
    auth.login("admin")
    cases = [
        ("/exam/gold", {"sample_id": samples[0].id, "annotation_id": ""}, b"give the sample id and the id of its reference"),
        ("/exam/gold", {"sample_id": "x", "annotation_id": "1"}, b"sample_id must be a whole number"),
        ("/exam/gold", {"sample_id": samples[0].id, "annotation_id": "77"}, b"no annotation 77"),
        (f"/exam/gold/{samples[0].id}/unmark", {}, b"is not gold"),
        ("/exam/overlap", {"fraction": "1.5"}, b"the overlap fraction must be within (0, 1]"),
        ("/exam/overlap", {"fraction": "half"}, b"fraction must be a number"),
        ("/exam/overlap", {"fraction": "0.5", "annotators": "1"}, b"2 to 10 annotators"),
    ]
    for path, form, message in cases:
        response = client.post(path, data=form, follow_redirects=True)
        assert message in response.data, path
    with db.session() as session:
        assert [(s.is_gold, s.annotations_needed) for s in session.scalars(select(Sample))] == [(False, 1)] * 4


def test_scripts_require_overlap_with_json(client, accounts, db, app_blobs):
    make_samples(db, app_blobs, 4, points=200)
    _, token = create_token(db, "admin", "script")
    headers = {**JSON, "Authorization": f"Bearer {token}"}
    response = client.post("/exam/overlap", headers=headers, json={"fraction": 0.5, "annotators": 3, "seed": 1})
    assert response.status_code == 200 and len(response.get_json()["samples"]) == 2
    bad = client.post("/exam/overlap", headers=headers, json={"fraction": 2})
    assert bad.status_code == 422 and "(0, 1]" in bad.get_json()["error"]
    snapshot = client.get("/exam/", headers=headers).get_json()
    assert snapshot["overlap"] == {"samples": 2, "answers_done": 0, "answers_needed": 6}
