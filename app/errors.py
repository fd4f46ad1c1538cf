"""One place that turns errors into responses: JSON for API clients, a page for people.
No traceback ever reaches a user; unexpected errors are logged with their traceback."""

from __future__ import annotations

import logging

from flask import Flask, Response, jsonify, render_template, request
from flask_wtf.csrf import CSRFError
from werkzeug.exceptions import HTTPException

from store.errors import FoldLoopError

log = logging.getLogger(__name__)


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

    @app.errorhandler(Exception)
    def _unexpected(error: Exception):
        log.exception("unhandled error on %s %s", request.method, request.path)
        return _respond(500, "internal error; it has been logged")
