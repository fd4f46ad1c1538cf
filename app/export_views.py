"""Downloading a round as an MCAP file (the round page's "Export MCAP" button).

The response body is the export generator itself, so the server sends each sample as it is
written and never holds the file in memory, however large the round. The view runs it up to
its first bytes before answering, so a database that cannot serve the export is an error
status (503 / 500 JSON), not a 200. Once the body flows, the status is sent: a failure after
that ends the response without its last chunk (waitress closes the connection; the client sees
an incomplete transfer, never a complete file), and the MCAP reader and the importer refuse
a file cut short.
"""

from __future__ import annotations

from collections.abc import Iterator

from flask import Blueprint, Response, current_app, request

from app.auth import role_required
from export.mcap_writer import COMPRESSIONS, ExportFilters, count_samples, iter_export
from store.errors import Conflict, InvalidInput, NotFound
from store.models import CollectionRound

export_views = Blueprint("export_views", __name__)


@export_views.get("/rounds/<int:round_id>/export.mcap")
@role_required("operator", "admin")
def round_mcap(round_id: int) -> Response:
    db, blobs = current_app.extensions["foldloop.store"]
    compression = request.args.get("compression", "zstd")
    if compression not in COMPRESSIONS:
        raise InvalidInput(f"unknown compression {compression!r}; choose one of {', '.join(COMPRESSIONS)}")
    # checked before streaming starts: once the body flows, the status can no longer change
    with db.session() as session:
        if session.get(CollectionRound, round_id) is None:
            raise NotFound(f"no round {round_id}")
    if count_samples(db, ExportFilters(round_id=round_id)) == 0:  # an empty file would only look like an export
        raise Conflict(f"round {round_id} has no samples yet, so there is nothing to export")
    export = iter_export(db, blobs, ExportFilters(round_id=round_id), compression=compression)  # type: ignore[arg-type]
    body = Started(export)  # the snapshot begun and the query run: a failure here is still an error status
    return Response(
        body,
        mimetype="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="round-{round_id}.mcap"'},
    )


class Started:
    """A response body that has already run up to its first piece, so what fails before it
    fails inside the view, while the status can still say so; then the rest as it comes.
    ``close`` (the WSGI server calls it, also when the client goes away) closes the generator,
    which ends its database snapshot."""

    def __init__(self, pieces: Iterator[bytes]) -> None:
        self._pieces = pieces
        self._first: list[bytes] = [next(pieces)]

    def __iter__(self) -> Started:
        return self

    def __next__(self) -> bytes:
        return self._first.pop() if self._first else next(self._pieces)

    def close(self) -> None:
        close = getattr(self._pieces, "close", None)
        if close is not None:
            close()
