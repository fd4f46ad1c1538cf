"""The round page's download: only operators and admins get it, it streams, and the body is
the round's export, on SQLite and PostgreSQL, through the test client and over a real socket;
a download that fails midway is an incomplete transfer, never a clean 200."""

from __future__ import annotations

import http.client
import io
import json
from contextlib import contextmanager

import pytest
from factories import PASSWORD
from flask import Flask
from mcap.reader import make_reader
from sqlalchemy.exc import OperationalError
from serving import served

from app import create_app
from app.export_views import export_views
from export import mcap_writer
from export.mcap_reader import InvalidExport, iter_samples, read_info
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


# --- over a real socket, as ``foldloop web`` serves it (waitress) ------------------------------


def download(port: int, path: str, cookie: str) -> tuple[int, dict[str, str], bytes, bool]:
    """GET ``path`` as the logged-in ``cookie``: (status, headers, the body, whether the body
    arrived whole). A chunked body cut short is what any HTTP client reports as an error
    (http.client: IncompleteRead; curl: exit 18; a browser: a failed download)."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        connection.request("GET", path, headers={"Cookie": f"session={cookie}", "Accept": "application/json"})
        response = connection.getresponse()
        try:
            return response.status, dict(response.getheaders()), response.read(), True
        except http.client.IncompleteRead as cut:
            return response.status, dict(response.getheaders()), cut.partial, False
    finally:
        connection.close()


def session_cookie(client) -> str:
    login(client, "operator")
    return client.get_cookie("session").value


def test_a_served_download_is_the_whole_round_and_decodes(exportable, client, tmp_path):
    """Issue 29: on PostgreSQL this answered 200 with a 381-byte file (the streaming cursor was
    refused in autocommit, after the first bytes had gone)."""
    round_id = round_of(exportable, exportable.long_sleeve_ids[0])
    with served(client.application) as port:
        status, headers, body, whole = download(port, f"/rounds/{round_id}/export.mcap", session_cookie(client))
    assert status == 200 and headers["Transfer-Encoding"] == "chunked" and whole
    path = tmp_path / "round.mcap"
    path.write_bytes(body)
    info = read_info(path)  # the file's summary: a cut file is refused here
    assert info.sample_count == len(exportable.long_sleeve_ids)
    assert [s.record.sample_id for s in iter_samples(path)] == exportable.long_sleeve_ids
    reader = make_reader(io.BytesIO(body), validate_crcs=True)
    assert [json.loads(m.data)["sample_id"] for _, _, m in reader.iter_messages(topics=["/sample"])] \
        == exportable.long_sleeve_ids


def test_a_download_that_fails_midway_is_an_incomplete_transfer_not_a_200(exportable, client, monkeypatch, tmp_path):
    """Once the status is sent it cannot change: a failure after the first sample must end the
    response without its last chunk (waitress closes the connection), so the client sees an
    incomplete transfer, and what it got is no file the reader or the importer accepts."""
    monkeypatch.setattr(mcap_writer, "ROWS_PER_BATCH", 1)
    real = mcap_writer._annotations_by_sample
    calls = []

    def fails_on_the_second_batch(session, sample_ids):
        calls.append(sample_ids)
        if len(calls) == 2:
            raise OperationalError("SELECT annotations", {}, Exception("server closed the connection unexpectedly"))
        return real(session, sample_ids)

    monkeypatch.setattr(mcap_writer, "_annotations_by_sample", fails_on_the_second_batch)
    round_id = round_of(exportable, exportable.long_sleeve_ids[0])
    with served(client.application) as port:
        status, headers, body, whole = download(port, f"/rounds/{round_id}/export.mcap", session_cookie(client))
    assert len(calls) == 2  # the first sample was written, the second batch failed
    assert status == 200 and headers["Transfer-Encoding"] == "chunked" and body.startswith(b"\x89MCAP0")
    assert not whole  # the last chunk never came: the client knows the download failed
    path = tmp_path / "cut.mcap"
    path.write_bytes(body)
    with pytest.raises(InvalidExport, match="truncated or damaged"):
        read_info(path)


def test_a_database_that_cannot_serve_the_export_is_a_503_before_any_byte(exportable, client, monkeypatch):
    """The view starts the export (its snapshot and query) before it answers, so a database
    that fails there gives an error status, not a 200 with a stub of a file."""
    db = client.application.extensions["foldloop.store"][0]

    @contextmanager
    def unavailable():
        raise OperationalError("BEGIN", {}, Exception("connection refused"))
        yield

    round_id = round_of(exportable, exportable.long_sleeve_ids[0])
    cookie = session_cookie(client)
    monkeypatch.setattr(db, "snapshot", unavailable)
    with served(client.application) as port:
        status, _, body, _ = download(port, f"/rounds/{round_id}/export.mcap", cookie)
    assert status == 503 and "unavailable" in json.loads(body)["error"]
