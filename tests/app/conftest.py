"""A fresh app and database per test (the Flask tutorial's fixtures), a logged-in client
helper for each role, and the browser tests' Chromium."""

from __future__ import annotations

from pathlib import Path

import pytest
from factories import PASSWORD, Accounts, make_accounts
from flask import Flask
from flask.testing import FlaskClient

from app import create_app
from tests.app.browsing import CHROMIUM, CHROMIUM_ARGS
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


@pytest.fixture(scope="module")
def browser(site):
    """One headless Chromium for a browser test module, for the app its ``site`` fixture serves
    (tests.app.browsing.served). Software WebGL (no GPU here) makes every viser frame slow; in
    its own renderer process (--isolate-origins: the same host, another port) the 3D view no
    longer holds up the page's keyboard handling."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM,
                                              args=[*CHROMIUM_ARGS, f"--isolate-origins={site['viser']}"])
        yield chromium
        chromium.close()
