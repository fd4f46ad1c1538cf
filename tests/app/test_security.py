"""Regression tests of issue 18's defects, each written to fail before its fix: the CSRF
bypass, 5xx on bad input, a refused request that wrote, sessions that outlived a logout,
unlimited password guessing and the missing security headers."""

from __future__ import annotations

import re
import time

import pytest
from factories import PASSWORD, make_samples
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import func, select

from app import create_app
from store.accounts import create_token
from store.db import Database
from store.enums import LeaseStatus, RoundStatus
from store.models import CollectionRound, Lease, User

INT32_MAX = 2**31 - 1


@pytest.fixture
def csrf_app(db: Database, tmp_path) -> Flask:
    """The app as it is served: CSRF checks on."""
    return create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                       "SECRET_KEY": "test-secret"})


def csrf_token(client: FlaskClient, path: str = "/auth/login") -> str:
    page = client.get(path).get_data(as_text=True)
    match = re.search(r'name="csrf-token" content="([^"]+)"', page)
    assert match, f"no CSRF token on {path}"
    return match.group(1)


def login(client: FlaskClient, username: str, password: str = PASSWORD):
    token = csrf_token(client)
    return client.post("/auth/login", data={"username": username, "password": password, "csrf_token": token})


def _round_status(db: Database, round_id: int) -> RoundStatus:
    with db.session() as session:
        return session.get(CollectionRound, round_id).status


# --- (1) CSRF ---------------------------------------------------------------------------------


def test_junk_bearer_header_does_not_skip_csrf_of_a_cookie_session(csrf_app, db, accounts, blobs):
    """Before: any ``Authorization: Bearer junk`` skipped CSRF while the cookie authenticated."""
    make_samples(db, blobs, 1)
    client = csrf_app.test_client()
    assert login(client, "operator").status_code == 302
    response = client.post("/operate/rounds/1/pause", headers={"Authorization": "Bearer junk"})
    assert response.status_code == 400
    assert _round_status(db, 1) is RoundStatus.running


def test_valid_token_is_used_instead_of_the_cookie(csrf_app, db, accounts):
    """A request with a valid token acts as the token's user, whatever cookie it carries."""
    _, token = create_token(db, "annotator0", "script")
    client = csrf_app.test_client()
    login(client, "admin")
    reply = client.get("/api/whoami", headers={"Authorization": f"Bearer {token}"})
    assert reply.get_json()["username"] == "annotator0"


def test_valid_token_needs_no_csrf(csrf_app, db, accounts, blobs):
    make_samples(db, blobs, 1)
    _, token = create_token(db, "operator", "script")
    response = csrf_app.test_client().post(
        "/operate/rounds/1/pause", headers={"Authorization": f"Bearer {token}", "Accept": "application/json"}
    )
    assert response.status_code == 200
    assert _round_status(db, 1) is RoundStatus.paused


# --- (2) bad input gives 4xx, never 5xx, on both databases ----------------------------------


@pytest.fixture
def any_app(any_db: Database, tmp_path) -> Flask:
    """The app on SQLite and on PostgreSQL (where out-of-range integers used to overflow)."""
    return create_app({"TESTING": True, "DATABASE_URL": any_db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                       "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})


@pytest.fixture
def admin_headers(any_db: Database) -> dict[str, str]:
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "admin", "fuzz")
    return {"Authorization": f"Bearer {token}", "Accept": "application/json"}


HUGE = 2**31


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", f"/operate/rounds/{HUGE}"),
        ("POST", f"/operate/rounds/{HUGE}/pause"),
        ("POST", f"/checkpoints/{HUGE}/publish"),
        ("POST", f"/exam/gold/{HUGE}/unmark"),
        ("GET", f"/rounds/{HUGE}/export.mcap"),
        ("GET", f"/operate/rounds/{10**30}"),
    ],
)
def test_ids_beyond_int32_in_paths_are_not_found(any_app, admin_headers, method, path):
    response = any_app.test_client().open(path, method=method, headers=admin_headers)
    assert response.status_code == 404
    assert "error" in response.get_json()


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": [HUGE], "episodes": 1}),
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": [1], "episodes": 10**40}),
        ("/exam/gold", {"sample_id": HUGE, "annotation_id": 1}),
        ("/exam/gold", {"sample_id": -HUGE - 1, "annotation_id": 1}),
    ],
)
def test_integers_beyond_int32_in_json_are_refused(any_app, admin_headers, path, body):
    response = any_app.test_client().post(path, json=body, headers=admin_headers)
    assert response.status_code == 422
    assert "2^31" in response.get_json()["error"]


@pytest.mark.parametrize(
    ("path", "form"),
    [
        ("/operate/rounds", {"name": "r", "category": "long_sleeve", "garment_ids": str(HUGE), "episodes": "1"}),
        ("/exam/gold", {"sample_id": "99999999999", "annotation_id": "1"}),
    ],
)
def test_integers_beyond_int32_in_forms_are_refused(any_app, admin_headers, path, form):
    response = any_app.test_client().post(path, data=form, headers=admin_headers)
    assert response.status_code == 422
    assert "2^31" in response.get_json()["error"]


@pytest.mark.parametrize(
    "body",
    [
        {"token": "x", "idempotency_key": "a\x00b", "annotation": {"action": "invalid", "invalid_reason": "r"}},
        {"token": "x", "idempotency_key": "k", "annotation": {"action": "invalid", "invalid_reason": "a\x00"}},
        {"token": "x\x00", "idempotency_key": "k", "annotation": {}},
        {"token": "x", "idempotency_key": "k" * 129, "annotation": {}},
        {"token": "x", "idempotency_key": "k", "annotation": {"seconds_spent": float("nan")}},
    ],
)
def test_nul_bytes_long_keys_and_nan_in_json_are_refused(any_app, any_db, body):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    response = any_app.test_client().post("/api/submit", json=body, headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 422
    assert "error" in response.get_json()


def test_nul_byte_in_the_login_form_is_refused(any_app, any_db):
    from factories import make_accounts

    make_accounts(any_db)
    response = any_app.test_client().post("/auth/login", data={"username": "ad\x00min", "password": PASSWORD})
    assert response.status_code == 422


@pytest.mark.parametrize("depth", [64, 50_000])
def test_deeply_nested_json_is_refused(any_app, any_db, depth):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    body = '{"token": "x", "idempotency_key": "k", "annotation": ' + "[" * depth + "]" * depth + "}"
    response = any_app.test_client().post("/api/submit", data=body, content_type="application/json",
                                          headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 400
    assert "nested" in response.get_json()["error"]


def test_a_body_over_the_size_limit_is_refused(any_app, any_db):
    from factories import make_accounts

    make_accounts(any_db)
    _, token = create_token(any_db, "annotator0", "fuzz")
    body = '{"token": "' + "x" * (3 * 1024 * 1024) + '"}'
    response = any_app.test_client().post("/api/heartbeat", data=body, content_type="application/json",
                                          headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 413
    assert "error" in response.get_json()


# --- (3) a refused request writes nothing ---------------------------------------------------


def _live_leases(db: Database) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(Lease.id)).where(Lease.status == LeaseStatus.live))


def test_lease_for_an_unknown_view_is_refused_before_leasing(app, db, accounts, blobs):
    """Before: 404, but a live lease had been committed and held the sample for the lease time."""
    make_samples(db, blobs, 1)
    _, token = create_token(db, "annotator0", "script")
    response = app.test_client().post("/api/lease", json={"view": "no-such-view"},
                                      headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 404
    assert _live_leases(db) == 0
