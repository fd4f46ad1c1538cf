"""How the console pages (operate, checkpoints, dashboard, exam) read a POST and answer it.

Every state change is a POST that a browser sends as a form and a script sends as JSON (with
``Accept: application/json``, usually with an API token). Both go through the same view and
the same validation; only the reply differs: a flash message and a redirect for people, a JSON
object for scripts. Errors a user caused (``FoldLoopError``) are flashed on the page they came
from, or answered as JSON with their status by ``app.errors``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from flask import Response, flash, jsonify, redirect, request
from flask_login import current_user

from app.errors import wants_json
from store.errors import FoldLoopError, InvalidInput


def posted() -> Mapping[str, Any]:
    """The POSTed fields: the JSON object a script sent, or the browser's form."""
    if request.is_json:
        body = request.get_json(silent=True)
        if not isinstance(body, dict):
            raise InvalidInput("the request body must be a JSON object")
        return body
    return request.form


def posted_list(data: Mapping[str, Any], name: str) -> list[Any]:
    """A multi-valued field: a JSON list, or every form value of that name."""
    if hasattr(data, "getlist"):
        return data.getlist(name)
    value = data.get(name, [])
    return value if isinstance(value, list) else [value]


def actor() -> dict[str, Any]:
    """Who is acting, as the store's operations take it (for the audit log)."""
    return {"actor": current_user.username, "user_id": current_user.id}


def done(message: str, back_to: str, status: int = 200, **payload: Any) -> Response | tuple[Response, int]:
    """A state change that worked: JSON for scripts, a flash and a redirect for people."""
    if wants_json():
        return jsonify(message=message, **payload), status
    flash(message)
    return redirect(back_to)


def refused(error: FoldLoopError, back_to: str) -> Response:
    """A state change the user got wrong: JSON clients get the error with its status (via
    ``app.errors``); people see it flashed on the page they came from."""
    if wants_json():
        raise error
    flash(str(error), "error")
    return redirect(back_to)
