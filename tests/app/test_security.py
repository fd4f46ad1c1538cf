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
