"""Downloading a round as an MCAP file (the round page's "Export MCAP" button).

The response body is the export generator itself, so the server sends each sample as it is
written and never holds the file in memory, however large the round.
"""

from __future__ import annotations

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
    body = iter_export(db, blobs, ExportFilters(round_id=round_id), compression=compression)  # type: ignore[arg-type]
    return Response(
        body,
        mimetype="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="round-{round_id}.mcap"'},
    )
