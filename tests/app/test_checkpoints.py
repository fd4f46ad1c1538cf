import re

from sqlalchemy import select

from store.accounts import create_token
from store.checkpoints import add_checkpoint, current_checkpoint
from store.enums import CheckpointStatus, GarmentCategory
from store.models import AuditEvent, Checkpoint

JSON = {"Accept": "application/json"}
LONG = GarmentCategory.long_sleeve


def _add(db, blobs, parent=None):
    return add_checkpoint(db, blobs, b"weights", category=LONG, config_name="small", parent_version=parent,
                          training_summary={"annotations_up_to": 41, "steps": 1200},
                          validation_metrics={"coverage": 0.8125, "nocs_loss": 0.031})


def test_page_shows_versions_with_summary_metrics_and_current(client, auth, accounts, db, app_blobs):
    auth.login("operator")
    assert b"No checkpoints yet" in client.get("/checkpoints/").data
    _add(db, app_blobs)
    page = client.get("/checkpoints/").data
    assert b"v1" in page and b"annotations_up_to" in page and b"1200" in page and b"0.8125" in page
    assert b"No checkpoint is current yet" in page and b"Publish &amp; make current" in page
    assert re.search(rb"<td>\d{4}-\d\d-\d\d \d\d:\d\d UTC</td>", page)  # when it was made, not an ISO string


def test_operator_publishes_rolls_back_and_retires_each_with_an_audit_event(client, auth, accounts, db, app_blobs):
    first, second = _add(db, app_blobs), _add(db, app_blobs, parent=1)
    auth.login("operator")
    for version in (first.version, second.version):
        assert client.post(f"/checkpoints/{version}/publish").status_code == 302
    assert current_checkpoint(db, LONG).version == 2
    client.post("/checkpoints/1/make-current")
    assert current_checkpoint(db, LONG).version == 1
    refused = client.post("/checkpoints/1/retire", follow_redirects=True)
    assert b"is current; roll back to another one first" in refused.data
    client.post("/checkpoints/2/retire")
    with db.session() as session:
        assert session.scalar(select(Checkpoint.status).where(Checkpoint.version == 2)) is CheckpointStatus.retired
        actions = [e.action for e in session.scalars(select(AuditEvent).where(AuditEvent.object_type == "checkpoint"))]
    assert actions == ["checkpoint.publish", "checkpoint.publish", "checkpoint.rollback", "checkpoint.retire"]
    page = client.get("/checkpoints/").data
    assert b"v1 <strong>(current)</strong>" in page
    for action in (b"checkpoint.publish", b"checkpoint.rollback", b"checkpoint.retire"):
        assert action in page
    # when it became current and each audit event, as people read a time (no raw ISO string)
    assert re.search(rb"since \d{4}-\d\d-\d\d \d\d:\d\d UTC", page)
    assert len(re.findall(rb"<tr><td>\d{4}-\d\d-\d\d \d\d:\d\d UTC</td><td>operator</td>", page)) == 4
    assert not re.search(rb"\d{4}-\d\d-\d\dT\d\d", page)


def test_json_clients_reject_and_read_checkpoints(client, accounts, db, app_blobs):
    _add(db, app_blobs)
    _, token = create_token(db, "operator", "script")
    headers = {**JSON, "Authorization": f"Bearer {token}"}
    missing_reason = client.post("/checkpoints/1/reject", headers=headers, json={})
    assert missing_reason.status_code == 422 and "say why" in missing_reason.get_json()["error"]
    assert client.post("/checkpoints/1/reject", headers=headers, json={"reason": "coverage fell"}).status_code == 200
    again = client.post("/checkpoints/1/publish", headers=headers)
    assert again.status_code == 409 and "rejected, not a candidate" in again.get_json()["error"]
    assert client.post("/checkpoints/9/publish", headers=headers).status_code == 404
    snapshot = client.get("/checkpoints/", headers=headers).get_json()
    assert snapshot["checkpoints"][0]["status"] == "rejected"
    assert snapshot["events"][0]["details"]["reason"] == "coverage fell"
