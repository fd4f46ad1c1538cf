"""One place that turns errors into responses: JSON for API clients, a page for people.
No traceback ever reaches a user; unexpected errors are logged with their traceback."""

from __future__ import annotations

import logging

from flask import Flask, Response, jsonify, render_template, request
from flask_wtf.csrf import CSRFError
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from werkzeug.exceptions import HTTPException

from store.errors import FoldLoopError

log = logging.getLogger(__name__)
DATABASE_RETRY_S = 5


def wants_json() -> bool:
    return request.path.startswith("/api/") or request.accept_mimetypes.best == "application/json"


def _respond(status: int, message: str) -> tuple[Response | str, int]:
    if wants_json():
        return jsonify(error=message), status
    return render_template("error.html", status=status, message=message), status


def init_app(app: Flask) -> None:
    @app.errorhandler(FoldLoopError)
    def _domain_error(error: FoldLoopError):
        return _respond(error.http_status, str(error))

    @app.errorhandler(CSRFError)
    def _csrf_error(error: CSRFError):
        return _respond(400, f"CSRF check failed: {error.description}")

    @app.errorhandler(HTTPException)
    def _http_error(error: HTTPException):
        return _respond(error.code or 500, error.description or error.name)

    @app.errorhandler(OperationalError)
    @app.errorhandler(PoolTimeout)
    def _database_down(error: Exception):
        # the database is unreachable (restarting, network): a retry soon may work, and the
        # pool's pre-ping reconnects by itself once it is back
        log.warning("database unavailable on %s %s: %s", request.method, request.path, str(error).splitlines()[0])
        message = "the database is unavailable right now; try again in a few seconds"
        headers = {"Retry-After": str(DATABASE_RETRY_S)}
        if wants_json():
            return jsonify(error=message), 503, headers
        # a bare page: the site's layout asks the database who is logged in
        return f"<!doctype html><title>Unavailable</title><h1>503</h1><p>{message.capitalize()}.</p>", 503, headers

    @app.errorhandler(Exception)
    def _unexpected(error: Exception):
        log.exception("unhandled error on %s %s", request.method, request.path)
        return _respond(500, "internal error; it has been logged")
