"""The annotation page: one sample at a time, keyboard first, the 3D view beside the questions.

The page is a thin client of the JSON API (``app.api``): it leases, fetches the sample and its
questions, heartbeats the lease, submits and skips through the same endpoints scripts use, so
there is one validation path. The 3D view is the viser client in an iframe (``app.viewer``
explains how it is bound to this page's user); without a viser server in the process the page
still works, with the model's points as the only way to answer point questions.

    GET /annotate/view/<view>?after=<version> -> the 3D view's state once it differs from
        ``version`` (the long poll of ``app.viewer.Viewer.wait_state``): how a click in the
        iframe reaches the page without polling.
    POST /annotate/release  form csrf_token, token -> {"sample_id"}: the page gives its lease
        back as it closes, by ``navigator.sendBeacon``, which cannot send headers.
"""

from __future__ import annotations

from collections.abc import Sequence
from urllib.parse import urlsplit

from flask import Blueprint, current_app, jsonify, render_template, request, url_for
from flask_login import current_user

from app import database
from app.auth import role_required
from store.enums import AnnotationAction
from store.errors import InvalidInput, NotFound
from store.leasing import release_lease
from store.skips import REASON_WORDS
from store.payloads import POINT_NAMES
from store.questions import COMPARISONS, table_targets

bp = Blueprint("annotate", __name__, url_prefix="/annotate")

# the key that chooses each answer on the page and the page's words for it, in the page's order
ACTION_KEYS: dict[AnnotationAction, tuple[str, str]] = {
    AnnotationAction.fling: ("f", "fling"),
    AnnotationAction.drag: ("d", "drag"),
    AnnotationAction.pick_and_place: ("p", "pick and place"),
    AnnotationAction.fold1: ("1", "fold1"),
    AnnotationAction.fold2: ("2", "fold2"),
    AnnotationAction.done: ("n", "done (folded)"),
    AnnotationAction.invalid: ("x", "invalid sample…"),
}


def action_choices() -> list[dict[str, object]]:
    """Every answer an annotator may give, as the page offers it: its value, key, label, the
    names of its points in the store's order and which of them are place targets (clicked on
    the table plane, not snapped to the cloth), so the page copies none of them."""
    return [{"value": action.value, "key": key, "label": label, "points": list(POINT_NAMES[action]),
             "targets": list(table_targets(action))}
            for action, (key, label) in ACTION_KEYS.items()]


# NOCS (x, y) of a shirt (robot_worker.sim.garment): x runs from the garment's right (0) to its
# left (1), y from the hem (0) to the collar (1); beyond SLEEVE_X of the middle lie the sleeves
SLEEVE_X = 0.3
TOP_Y, BOTTOM_Y = 0.7, 0.3


def nocs_words(nocs: Sequence[float]) -> str:
    """Where on the garment a predicted NOCS point is, in words ("left shoulder", "right hem"),
    so a fling pair reads as what it grasps instead of two candidate numbers."""
    x, y = float(nocs[0]), float(nocs[1])
    side = "left" if x >= 0.5 else "right"
    if abs(x - 0.5) > SLEEVE_X:
        return f"{side} sleeve"
    if abs(x - 0.5) < 0.1:
        return "collar" if y > TOP_Y else ("hem middle" if y < BOTTOM_Y else "middle")
    part = "shoulder" if y > TOP_Y else ("hem" if y < BOTTOM_Y else "side")
    return f"{side} {part}"


def skip_choices() -> list[dict[str, str]]:
    """The reasons a skip may give, keyed 1, 2, 3 on the page's skip step."""
    return [{"value": reason.value, "key": str(n), "label": words}
            for n, (reason, words) in enumerate(REASON_WORDS.items(), start=1)]


def _page_host() -> str:
    """The host name the browser used for this page, so the iframe goes to the same host."""
    hostname = urlsplit(f"//{request.host}").hostname or "127.0.0.1"
    return f"[{hostname}]" if ":" in hostname else hostname


@bp.get("/")
@role_required("annotator", "admin")
def index():
    viewer = current_app.extensions.get("foldloop.viewer")
    view_id = viewer_url = None
    if viewer is not None:
        view_id, token = viewer.open_view(current_user.id)
        viewer_url = viewer.client_url(_page_host(), token, request.scheme)
    config = {
        "view": view_id,
        "lease_seconds": int(current_app.config["LEASE_SECONDS"]),
        "comparisons": COMPARISONS,
        "actions": action_choices(),
        "skip_reasons": skip_choices(),
        "urls": {
            "lease": url_for("api.lease"),
            "sample": url_for("api.sample"),
            "heartbeat": url_for("api.heartbeat"),
            "submit": url_for("api.submit"),
            "skip": url_for("api.skip"),
            "check": url_for("api.check"),
            "release": url_for("annotate.release"),
            "view": url_for("api.view_state", view_id=view_id) if view_id else None,
            "view_changes": url_for("annotate.view_changes", view_id=view_id) if view_id else None,
        },
    }
    return render_template("annotate/index.html", config=config, viewer_url=viewer_url)


@bp.get("/view/<view_id>")
@role_required("annotator", "admin")
def view_changes(view_id: str):
    """The long poll of the page's 3D view: answers when the view's version is no longer
    ``?after=`` (or after ``app.viewer.LONG_POLL_S`` unchanged)."""
    viewer = current_app.extensions.get("foldloop.viewer")
    if viewer is None:
        raise NotFound("this web process runs no 3D view")
    after = request.args.get("after", type=int)
    if after is None:
        raise InvalidInput("'after' (the version of the 3D view the page has, an integer) is required")
    return jsonify(viewer.wait_state(view_id, current_user.id, after))


@bp.post("/release")
@role_required("annotator", "admin")
def release():
    """Give the leased sample back unanswered as the page closes. The page sends this with
    ``navigator.sendBeacon`` (a request that outlives the page, which fetch's keepalive does
    not promise everywhere), and a beacon cannot set headers: the CSRF token travels as the
    form field ``csrf_token`` (checked by ``app.auth`` before this view runs) and the lease
    token as ``token``."""
    token = request.form.get("token", "")
    if not token:
        raise InvalidInput("'token' (the lease token, as a form field) is required")
    return jsonify(sample_id=release_lease(database(), token, current_user.id))
