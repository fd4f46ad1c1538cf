"""Shared pieces of the reliability suites (issue 18): the app as it is served (CSRF on), a
store with accounts, tokens and a few samples, one logged-in client per identity, and the scale.

``FOLDLOOP_RELIABILITY_SCALE`` (default 1, the CI size that ``make test`` runs) multiplies the
number of fuzzed requests, load clients' cycles and kill points; the full runs of the issue use
e.g. ``FOLDLOOP_RELIABILITY_SCALE=20``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from factories import PASSWORD, make_accounts, make_samples
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import func, inspect, select

from app import create_app
from store.accounts import create_token, create_user, revoke_token, set_active
from store.blobs import LocalBlobStore
from store.db import Database
from store.models import Base

SCALE = float(os.environ.get("FOLDLOOP_RELIABILITY_SCALE", "1"))


def scaled(n: int) -> int:
    """``n`` at the CI scale, times FOLDLOOP_RELIABILITY_SCALE."""
    return max(1, round(n * SCALE))


@dataclass
class Identity:
    """Who sends a request: headers to send and, for cookie sessions, the client holding the
    cookie and its CSRF token."""

    name: str
    role: str | None  # the role the app should see; None: nobody (anonymous, revoked, disabled)
    client: FlaskClient
    headers: dict[str, str] = field(default_factory=dict)
    csrf: str | None = None

    def open(self, method: str, path: str, **kwargs):
        headers = {"Accept": "application/json", **self.headers, **kwargs.pop("headers", {})}
        if self.csrf and method not in {"GET", "HEAD", "OPTIONS"}:
            headers["X-CSRFToken"] = self.csrf
        return self.client.open(path, method=method, headers=headers, **kwargs)


def csrf_of(client: FlaskClient) -> str:
    page = client.get("/auth/login").get_data(as_text=True)
    return re.search(r'name="csrf-token" content="([^"]+)"', page).group(1)


def logged_in(app: Flask, username: str) -> tuple[FlaskClient, str]:
    client = app.test_client()
    token = csrf_of(client)
    response = client.post("/auth/login", data={"username": username, "password": PASSWORD, "csrf_token": token})
    assert response.status_code == 302, f"{username} could not log in"
    return client, csrf_of(client)


@dataclass
class World:
    app: Flask
    db: Database
    blobs: LocalBlobStore
    identities: dict[str, Identity]


def build_world(db: Database, tmp_path: Path, *, samples: int = 3) -> World:
    """The served app (CSRF on) over ``db`` with every kind of caller the authorisation
    matrix names: anonymous, each role by cookie and by token, a revoked token, a disabled user."""
    app = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "reliability-secret"})
    blobs = app.extensions["foldloop.store"][1]
    make_accounts(db)
    make_samples(db, blobs, samples, points=400)
    create_user(db, "disabled", PASSWORD, "annotator")
    anonymous = app.test_client()
    identities = {"anonymous": Identity("anonymous", None, anonymous, csrf=csrf_of(anonymous))}
    for username, role in (("annotator0", "annotator"), ("operator", "operator"), ("admin", "admin")):
        client, csrf = logged_in(app, username)
        identities[f"{role} cookie"] = Identity(f"{role} cookie", role, client, csrf=csrf)
        _, token = create_token(db, username, "reliability")
        identities[f"{role} token"] = Identity(f"{role} token", role, app.test_client(),
                                               {"Authorization": f"Bearer {token}"})
    revoked, token = create_token(db, "annotator1", "revoked")
    revoke_token(db, revoked.id)
    identities["revoked token"] = Identity("revoked token", None, app.test_client(), {"Authorization": f"Bearer {token}"})
    client, csrf = logged_in(app, "disabled")
    _, token = create_token(db, "disabled", "before disabling")
    set_active(db, "disabled", False)
    identities["disabled cookie"] = Identity("disabled cookie", None, client, csrf=csrf)
    identities["disabled token"] = Identity("disabled token", None, app.test_client(), {"Authorization": f"Bearer {token}"})
    return World(app, db, blobs, identities)


# what any request may change without writing anything of its own: the token's last use, and
# the login throttle that a wrong password is meant to write
IGNORED_COLUMNS = {("api_tokens", "last_used_at")}
IGNORED_TABLES = {"login_throttles"}


def snapshot(db: Database) -> dict[str, list[tuple]]:
    """Every row of every table (but IGNORED_*), ordered by primary key: what a refused or
    failed request must leave exactly as it was."""
    rows = {}
    with db.session() as session:
        for table in Base.metadata.sorted_tables:
            if table.name in IGNORED_TABLES:
                continue
            columns = [c for c in table.columns if (table.name, c.name) not in IGNORED_COLUMNS]
            rows[table.name] = [tuple(row) for row in session.execute(select(*columns).order_by(*table.primary_key))]
    return rows


def row_counts(db: Database) -> dict[str, int]:
    """Rows per table: what a refused request must leave as it was."""
    with db.session() as session:
        tables = inspect(db.engine).get_table_names()
        return {table.name: session.scalar(select(func.count()).select_from(table))
                for table in Base.metadata.sorted_tables if table.name in tables}
