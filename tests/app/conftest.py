"""A fresh app and database per test (the Flask tutorial's fixtures) and a logged-in client
helper for each role."""

from __future__ import annotations

from pathlib import Path

import pytest
from factories import PASSWORD, Accounts, make_accounts
from flask import Flask
from flask.testing import FlaskClient

from app import create_app
from store.blobs import LocalBlobStore
from store.db import Database


@pytest.fixture
def app(db: Database, tmp_path: Path) -> Flask:
    return create_app(
        {
            "TESTING": True,
            "DATABASE_URL": db.url,
            "BLOB_DIR": str(tmp_path / "blobs"),
            "SECRET_KEY": "test-secret",
            "WTF_CSRF_ENABLED": False,
        }
    )


@pytest.fixture
def app_blobs(app: Flask) -> LocalBlobStore:
    """The blob store the app itself reads."""
    return app.extensions["foldloop.store"][1]


@pytest.fixture
def accounts(db: Database) -> Accounts:
    return make_accounts(db)


class AuthActions:
    def __init__(self, client: FlaskClient) -> None:
        self._client = client

    def login(self, username: str, password: str = PASSWORD):
        return self._client.post("/auth/login", data={"username": username, "password": password})

    def logout(self):
        return self._client.post("/auth/logout")


@pytest.fixture
def auth(client: FlaskClient) -> AuthActions:
    return AuthActions(client)


@pytest.fixture
def client(app: Flask) -> FlaskClient:
    return app.test_client()
