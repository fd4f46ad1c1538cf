import re

from factories import make_garment, make_samples
from sqlalchemy import func, select

from store.accounts import create_token
from store.enums import Backend, GarmentCategory, RoundPolicy, RoundStatus
from store.models import AuditEvent, CollectionRound
from store.rounds import heartbeat

JSON = {"Accept": "application/json"}

# every page and action of the operator console, checkpoints, dashboard and exam areas
OPERATOR_ROUTES = [
    ("get", "/operate/"),
    ("get", "/operate/rounds/1"),
    ("post", "/operate/rounds"),
    ("post", "/operate/rounds/1/pause"),
    ("get", "/checkpoints/"),
    ("post", "/checkpoints/1/publish"),
    ("post", "/checkpoints/1/make-current"),
    ("post", "/checkpoints/1/retire"),
    ("post", "/checkpoints/1/reject"),
    ("get", "/dashboard/"),
    ("get", "/dashboard/plots/rounds.svg"),
]
ADMIN_ROUTES = [("get", "/exam/"), ("post", "/exam/gold"), ("post", "/exam/gold/1/unmark"), ("post", "/exam/overlap")]


def _round_count(db):
    with db.session() as session:
        return session.scalar(select(func.count(CollectionRound.id)))


def test_each_page_and_action_refuses_the_wrong_roles(client, auth, accounts, db):
    for method, path in OPERATOR_ROUTES + ADMIN_ROUTES:
        response = getattr(client, method)(path)
        assert response.status_code == 302 and "/auth/login" in response.headers["Location"], path
        assert getattr(client, method)(path, headers=JSON).status_code == 401, path
    auth.login("annotator0")
    for method, path in OPERATOR_ROUTES + ADMIN_ROUTES:
        assert getattr(client, method)(path).status_code == 403, path
    _, token = create_token(db, "operator", "script")
    for method, path in ADMIN_ROUTES:
        response = getattr(client, method)(path, headers={**JSON, "Authorization": f"Bearer {token}"})
        assert response.status_code == 403 and "admin" in response.get_json()["error"], path


def test_operator_starts_a_round_from_the_form(client, auth, accounts, db, app_blobs):
    garment = make_garment(db)
    _published(db, app_blobs)
    auth.login("operator")
    page = client.get("/operate/")
    assert garment.name.encode() in page.data and b'value="0.05"' in page.data
    response = client.post("/operate/rounds", data={
        "name": "morning", "category": "long_sleeve", "garment_ids": [str(garment.id)], "episodes": "3",
        "checkpoint": "latest", "exploration_rate": "0.1", "backend": "sim",
    })
    assert response.status_code == 302
    with db.session() as session:
        created = session.scalars(select(CollectionRound)).one()
        event = session.scalars(select(AuditEvent).where(AuditEvent.action == "round.start")).one()
    assert (created.name, created.target_episodes, created.exploration_rate) == ("morning", 3, 0.1)
    assert created.pinned_checkpoint_version is None and event.actor == "operator"
    assert created.policy is RoundPolicy.checkpoint and b'<option value="expert"' in page.data
    detail = client.get(response.headers["Location"])
    assert b"Round 1: morning" in detail.data and detail.data.count(b"ls-train-000") >= 3
    assert b"Nothing to export yet" in detail.data  # no step logged yet: no download of an empty file


BAD_ROUND_FORMS = [
    ({"garment_ids": ["999"]}, b"unknown garment 999"),
    ({"garment_ids": []}, b"choose at least one garment"),
    ({"exploration_rate": "1.5"}, b"exploration rate must be a fraction within [0, 1]"),
    ({"episodes": "-2"}, b"episodes must be between 1 and"),
    ({"episodes": "many"}, b"episodes must be a whole number"),
    ({"checkpoint": "7"}, b"checkpoint v7 is not a published checkpoint"),
    ({"category": "short_sleeve"}, b"is long_sleeve, not short_sleeve"),
    ({"backend": "hologram"}, b"unknown backend 'hologram'"),
    ({"policy": "oracle"}, b"unknown policy 'oracle'"),
    ({"policy": "expert", "backend": "rig"}, b"scripted expert runs only in the simulator (backend sim), not on rig"),
]


def test_bad_round_form_says_why_and_creates_nothing(client, auth, accounts, db):
    garment = make_garment(db)
    auth.login("operator")
    for change, message in BAD_ROUND_FORMS:
        form = {"category": "long_sleeve", "garment_ids": [str(garment.id)], "episodes": "3",
                "exploration_rate": "0.05", "backend": "sim", **change}
        response = client.post("/operate/rounds", data=form)
        assert response.status_code == 422, change
        assert message in response.data.replace(b"&#39;", b"'"), change
        assert b'class="flash error"' in response.data
    assert _round_count(db) == 0


def test_scripts_start_and_steer_rounds_with_json_and_a_token(client, accounts, db, app_blobs):
    garment = make_garment(db, "ss-1", GarmentCategory.short_sleeve)
    _published(db, app_blobs, GarmentCategory.short_sleeve)
    _, token = create_token(db, "operator", "script")
    headers = {**JSON, "Authorization": f"Bearer {token}"}
    started = client.post("/operate/rounds", headers=headers, json={
        "category": "short_sleeve", "garment_ids": [garment.id], "episodes": 2, "backend": "replay"})
    assert started.status_code == 201
    round_id = started.get_json()["round"]["id"]
    assert client.post(f"/operate/rounds/{round_id}/pause", headers=headers).get_json()["round"]["status"] == "paused"
    conflict = client.post(f"/operate/rounds/{round_id}/pause", headers=headers)
    assert conflict.status_code == 409 and "it is paused" in conflict.get_json()["error"]
    assert client.post(f"/operate/rounds/{round_id}/resume", headers=headers).status_code == 200
    assert client.post(f"/operate/rounds/{round_id}/abort", headers=headers).status_code == 200
    expert = client.post("/operate/rounds", headers=headers, json={
        "category": "short_sleeve", "garment_ids": [garment.id], "episodes": 2, "policy": "expert"})
    assert expert.status_code == 201
    assert client.get("/operate/", headers=headers).get_json()["rounds"][0]["policy"] == "expert"
    with db.session() as session:
        assert session.get(CollectionRound, round_id).status is RoundStatus.aborted
    bad = client.post("/operate/rounds", headers=headers, json={"category": "short_sleeve", "garment_ids": [garment.id],
                                                                 "episodes": 2, "exploration_rate": 1.5})
    assert bad.status_code == 422 and "exploration rate" in bad.get_json()["error"]
    assert _round_count(db) == 2


def test_console_shows_rounds_steps_workers_and_backlog(client, auth, accounts, db, app_blobs):
    make_samples(db, app_blobs, 3, points=200)
    heartbeat(db, "sim-0", state="running", hostname="lab-pc", episode_id=1)
    auth.login("operator")
    page = client.get("/operate/").data
    assert b"sim-0" in page and b"lab-pc" in page and b"s ago" in page
    assert b"<strong>3</strong> samples waiting (3 answers needed)" in page
    snapshot = client.get("/operate/", headers=JSON).get_json()
    assert snapshot["backlog"]["samples_waiting"] == 3
    assert snapshot["workers"][0]["age_seconds"] < 60 and not snapshot["workers"][0]["stale"]
    assert snapshot["rounds"][0]["episodes"] == {"running": 1}
    detail = client.get("/operate/rounds/1").data
    # coverage per step from the samples' metrics: 0.50 -> 0.55, 0.52 -> 0.57, 0.54 -> 0.59
    for before, after in (("50.0", "55.0"), ("52.0", "57.0"), ("54.0", "59.0")):
        assert f"{before} % → {after} %".encode() in detail
    assert b'href="/rounds/1/export.mcap"' in detail  # the download button, now that there are steps
    assert client.get("/operate/rounds/99").status_code == 404


def _published(db, app_blobs, category=GarmentCategory.long_sleeve):
    from store.checkpoints import add_checkpoint, publish_checkpoint

    checkpoint = add_checkpoint(db, app_blobs, b"weights", category=category, config_name="tiny",
                                parent_version=None, training_summary={}, validation_metrics={})
    return publish_checkpoint(db, checkpoint.version, actor="test")


def _form(garment, **change):
    return {"category": "long_sleeve", "garment_ids": [str(garment.id)], "episodes": "2", "checkpoint": "latest",
            "exploration_rate": "0.05", "backend": "sim", **change}


def test_latest_with_nothing_published_is_refused_with_the_way_out(client, auth, accounts, db, app_blobs):
    garment = make_garment(db)
    auth.login("operator")
    refused = client.post("/operate/rounds", data=_form(garment))
    text = refused.get_data(as_text=True).replace("&#39;", "'").replace("&#34;", '"')
    assert refused.status_code == 422 and _round_count(db) == 0
    assert "no checkpoint of long_sleeve is published yet" in text and "scripted expert" in text
    assert client.post("/operate/rounds", data=_form(garment, policy="expert")).status_code == 302
    _published(db, app_blobs)
    assert client.post("/operate/rounds", data=_form(garment)).status_code == 302
    assert _round_count(db) == 2


def test_console_says_when_no_worker_runs_a_live_round_and_how_to_start_one(client, auth, accounts, db):
    garment = make_garment(db)
    auth.login("operator")
    client.post("/operate/rounds", data=_form(garment, policy="expert"))
    page = client.get("/operate/").get_data(as_text=True)
    assert "No worker is alive for round 1" in page and "<code>foldloop worker --backend sim</code>" in page
    assert "foldloop worker --backend sim" in client.get("/operate/rounds/1").get_data(as_text=True)
    heartbeat(db, "sim-0", state="idle", backend=Backend.sim)
    assert "No worker is alive" not in client.get("/operate/").get_data(as_text=True)


def test_round_actions_return_to_the_round_page_and_abort_is_confirmed(client, auth, accounts, db):
    garment = make_garment(db)
    auth.login("operator")
    client.post("/operate/rounds", data=_form(garment, policy="expert"))
    page = client.get("/operate/rounds/1").get_data(as_text=True)
    abort = re.search(r'<form[^>]*action="/operate/rounds/1/abort"[^>]*>.*?</form>', page, re.S).group(0)
    assert "data-confirm=" in abort and 'class="danger"' in abort
    pause = re.search(r'<form[^>]*action="/operate/rounds/1/pause"[^>]*>.*?</form>', page, re.S).group(0)
    assert 'class="danger"' not in pause and 'class="secondary"' not in pause  # pause is the primary action
    assert client.post("/operate/rounds/1/pause").headers["Location"].endswith("/operate/rounds/1")
    assert client.post("/operate/rounds/1/abort").headers["Location"].endswith("/operate/rounds/1")
    # its 2 episodes were aborted, none done: the console does not say "2 / 2"
    console = client.get("/operate/").get_data(as_text=True)
    assert "0 / 2" in console and "2 / 2" not in console


def test_the_garment_list_follows_the_chosen_category(client, auth, accounts, db):
    make_garment(db, "ls-1")
    make_garment(db, "ss-1", GarmentCategory.short_sleeve)
    auth.login("operator")
    page = client.get("/operate/").get_data(as_text=True)
    assert 'data-category="long_sleeve"' in page and 'data-category="short_sleeve"' in page
    assert 'src="/static/operate/operate.js"' in page
    # the first category is chosen at first, so only its garments are shown (the script follows a change)
    assert '<div class="garment" data-category="short_sleeve" hidden>' in page
    assert '<div class="garment" data-category="long_sleeve">' in page


def test_an_empty_round_has_nothing_to_export_and_says_so(client, auth, accounts, db, app_blobs):
    garment = make_garment(db)
    auth.login("operator")
    client.post("/operate/rounds", data=_form(garment, policy="expert"))
    page = client.get("/operate/rounds/1").get_data(as_text=True)
    assert "Nothing to export yet" in page and "export.mcap" not in page
    response = client.get("/rounds/1/export.mcap", headers=JSON)
    assert response.status_code == 409 and "round 1 has no samples yet" in response.get_json()["error"]
    assert 'rel="icon" href="/static/favicon.svg"' in page and client.get("/static/favicon.svg").status_code == 200
