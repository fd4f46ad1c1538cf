"""The round page's download: only operators and admins get it, it streams, and the body is
the round's export."""

from __future__ import annotations

import io
import json

import pytest
from factories import PASSWORD
from flask import Flask
from mcap.reader import make_reader

from app import create_app
from app.export_views import export_views
from store.models import Sample


@pytest.fixture
def client(exportable):
    app: Flask = create_app({
        "TESTING": True,
        "DATABASE_URL": exportable.db.url,
        "BLOB_DIR": str(exportable.blobs.root),
        "SECRET_KEY": "test",
        "WTF_CSRF_ENABLED": False,
    })
    if "export_views" not in app.blueprints:  # until the app factory registers it
        app.register_blueprint(export_views)
    return app.test_client()


def login(client, username: str) -> None:
    response = client.post("/auth/login", data={"username": username, "password": PASSWORD})
    assert response.status_code == 302


def round_of(exportable, sample_id: int) -> int:
    with exportable.db.session() as session:
        return session.get(Sample, sample_id).episode.round_id


@pytest.mark.parametrize("username", ["operator", "admin"])
def test_operators_and_admins_download_the_round_streamed(exportable, client, username):
    login(client, username)
    round_id = round_of(exportable, exportable.short_sleeve_ids[0])
    response = client.get(f"/rounds/{round_id}/export.mcap")
    assert response.status_code == 200 and response.is_streamed
    assert response.headers["Content-Disposition"] == f'attachment; filename="round-{round_id}.mcap"'
    reader = make_reader(io.BytesIO(response.data))
    ids = [json.loads(m.data)["sample_id"] for _, _, m in reader.iter_messages(topics=["/sample"])]
    assert ids == exportable.short_sleeve_ids
    assert json.loads(next(iter(reader.iter_metadata())).metadata["filters"])["round"] == round_id


def test_annotators_and_strangers_are_kept_out(exportable, client):
    round_id = round_of(exportable, exportable.long_sleeve_ids[0])
    assert client.get(f"/rounds/{round_id}/export.mcap").status_code == 302  # to the login page
    login(client, "annotator0")
    assert client.get(f"/rounds/{round_id}/export.mcap").status_code == 403


def test_unknown_round_and_compression_are_refused(exportable, client):
    login(client, "operator")
    assert client.get("/rounds/999/export.mcap").status_code == 404
    round_id = round_of(exportable, exportable.long_sleeve_ids[0])
    assert client.get(f"/rounds/{round_id}/export.mcap?compression=bz2").status_code == 422
