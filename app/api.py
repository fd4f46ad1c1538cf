"""The JSON API: everything the annotation page does, for scripts and the simulated annotator.

Scripts send ``Authorization: Bearer <token>``; the annotation page calls the same endpoints
with its session cookie and an ``X-CSRFToken`` header, so people and scripts take exactly one
path through validation. Every refusal is a 4xx with ``{"error": message}`` (``app.errors``),
and a refused request writes nothing.

    POST /api/lease       {"view"?, "idempotency_key"?} -> {"lease": {...} | null, "progress": {...}}
    POST /api/heartbeat   {"token"}                     -> {"expires_at"}
    GET  /api/sample      X-Lease-Token, ?arrays=xyz,rgb -> the sample, its prediction, its questions
    POST /api/submit      {"token", "idempotency_key", "annotation"} -> {"annotation_id", ...}
    POST /api/check       {"token", "action", "points"} -> {"refusal", "best_vs_all_unasked"}
    POST /api/skip        {"token", "reason"?}          -> {"sample_id", "reason"}
    GET  /api/progress, GET /api/whoami
    GET|POST /api/view/<view>                           -> the 3D view's picked points (app.viewer)

Arrays travel as base64 of little-endian bytes: xyz as float16 (millimetre-level precision is
all a person clicking needs, half the bytes of float32), rgb as uint8.
"""

from __future__ import annotations

import base64
import datetime as dt
from collections.abc import Iterable
from typing import Any

import numpy as np
from flask import Blueprint, current_app, jsonify, request
from flask_login import current_user
from sqlalchemy.orm import joinedload

from app import database
from app.annotate import nocs_words
from app.auth import role_required
from app.sample_cache import cached_arrays, sample_payloads
from store import leasing, questions, skips
from policy.types import POINT_ACTIONS, Prediction
from store.enums import ActionType, AnnotationAction
from store.errors import InvalidInput, NotFound
from store.leasing import (annotation_by_key, annotator_progress, lease_next_sample, release_lease, renew_lease,
                           submit_annotation)
from store.models import Episode, Lease, Sample, utcnow
from store.payloads import POINT_COUNTS, POINT_NAMES, parse_annotation
from store.samples import load_arrays

bp = Blueprint("api", __name__, url_prefix="/api")

ANNOTATORS = ("annotator", "admin")
WIRE_ARRAYS = {"xyz": np.dtype("<f2"), "rgb": np.dtype("u1")}


def _body() -> dict[str, Any]:
    body = request.get_json(silent=True)
    if not isinstance(body, dict):
        raise InvalidInput("send a JSON object with Content-Type: application/json")
    return body


def _text(body: dict[str, Any], key: str) -> str:
    value = body.get(key)
    if not isinstance(value, str) or not value:
        raise InvalidInput(f"{key!r} (a non-empty string) is required")
    return value


def live_lease(token: str, user_id: int) -> Lease:
    """The caller's live lease for ``token``, or a LeaseError that says what is wrong with it."""
    return leasing.live_lease(database(), token, user_id)


def leased_sample(token: str) -> tuple[Lease, Sample]:
    """The caller's live lease for ``token`` and its sample, episode, round and garment loaded
    (the one "load it or refuse" of the views that show a leased sample); LeaseError when not theirs."""
    lease = live_lease(token, current_user.id)
    return lease, _sample_of(lease.sample_id)


def _sample_of(sample_id: int) -> Sample:
    """A leased sample with its episode, round and garment loaded."""
    with database().session() as session:
        row = session.get(Sample, sample_id, options=[joinedload(Sample.episode).joinedload(Episode.round)])
    assert row is not None  # the lease's foreign key guarantees it
    return row


def progress(user_id: int) -> dict[str, int]:
    """What the page shows beside the questions: answers today, and the backlog's samples this
    annotator has not answered yet."""
    midnight = dt.datetime.combine(utcnow().date(), dt.time(), tzinfo=dt.timezone.utc)
    done_today, queue = annotator_progress(database(), user_id, since=midnight)
    return {"done_today": done_today, "queue": queue}


@bp.get("/whoami")
@role_required("annotator", "operator", "admin")
def whoami():
    return jsonify(id=current_user.id, username=current_user.username, role=current_user.role.value)


@bp.get("/progress")
@role_required(*ANNOTATORS)
def progress_view():
    return jsonify(progress(current_user.id))


@bp.post("/lease")
@role_required(*ANNOTATORS)
def lease():
    """The next sample for this annotator in the configured queue order, gold mixed in. A
    retry with the same idempotency key gets the same lease; an annotator holds at most
    MAX_LIVE_LEASES live leases (their oldest are given back first)."""
    body = request.get_json(silent=True) or {}  # no body, or an object: the edge refuses any other JSON
    view = str(body["view"]) if body.get("view") else None
    if view is not None:
        _viewer().check_owner(view, current_user.id)  # refuse before anything is written
    config = current_app.config
    grant = lease_next_sample(
        database(),
        current_user.id,
        order=config["QUEUE_ORDER"],
        gold_rate=float(config["GOLD_RATE"]),
        lease_seconds=int(config["LEASE_SECONDS"]),
        max_live=int(config["MAX_LIVE_LEASES"]),
        idempotency_key=_text(body, "idempotency_key") if "idempotency_key" in body else None,
    )
    if grant is None:
        return jsonify(lease=None, progress=progress(current_user.id))
    if view is not None:
        try:
            if _viewer().sample_of(view) != grant.sample_id:  # a retried lease: the view shows it already
                _show_sample(view, grant.sample_id)  # granted just now: the lease needs no look-up
            _viewer().lease_checked(view, current_user.id, grant.token)
        except Exception:
            release_lease(database(), grant.token, current_user.id)  # a refused request holds nothing
            raise
    return jsonify(
        lease={
            "token": grant.token,
            "lease_id": grant.lease_id,
            "sample_id": grant.sample_id,
            "expires_at": grant.expires_at.isoformat(),
            "lease_seconds": int(config["LEASE_SECONDS"]),
        },
        progress=progress(current_user.id),
    )


@bp.post("/heartbeat")
@role_required(*ANNOTATORS)
def heartbeat():
    expires_at = renew_lease(
        database(), _text(_body(), "token"), current_user.id, lease_seconds=int(current_app.config["LEASE_SECONDS"])
    )
    return jsonify(expires_at=expires_at.isoformat())


@bp.post("/skip")
@role_required(*ANNOTATORS)
def skip():
    """Give the leased sample back. With a ``reason`` (``store.skips``) it is a skip: kept for
    operators, and the sample goes to the back of this annotator's queue; without one (the
    page closed) the sample is only given back."""
    body = _body()
    reason = skips.parse_reason(body["reason"]) if "reason" in body else None
    sample_id = release_lease(database(), _text(body, "token"), current_user.id, reason=reason)
    return jsonify(sample_id=sample_id, reason=None if reason is None else reason.value)


def _wire(array: np.ndarray, dtype: np.dtype) -> dict[str, Any]:
    data = np.ascontiguousarray(array, dtype=dtype)
    return {"dtype": dtype.str, "shape": list(data.shape), "base64": base64.b64encode(data.tobytes()).decode()}


def prediction_of(sample: Sample) -> Prediction | None:
    """The sample's prediction as the policy wrote it; None for a step no model predicted."""
    return None if sample.prediction is None else Prediction.from_dict(sample.prediction)


def _model_points(sample: Sample) -> dict[str, list[list[float]]]:
    """Per action type, the points the model (or, for the executed action, the robot) gives:
    the best fling pair, the points of each pick/place head in the store's order (left pick,
    right pick, left place, right place), and the executed points for the executed action type
    when the model has none."""
    prediction = prediction_of(sample)
    found: dict[str, list[list[float]]] = {}
    if prediction is not None:
        found[ActionType.fling.value] = prediction.best_pair_xyz.tolist()
        for action in POINT_ACTIONS:
            points = np.concatenate(prediction.pick_place(action))  # (4, 3) world
            if np.isfinite(points).all():  # none from a model older than that action's head
                found[action.value] = points.tolist()
    executed = sample.action_type.value if sample.action_type is not None else None
    if executed is not None and executed not in found and sample.action_points:
        if len(sample.action_points) == POINT_COUNTS[AnnotationAction(executed)]:
            found[executed] = [list(point) for point in sample.action_points]
    return found


def refusal(sample: Sample, action: str, points: list[list[float]], cloud: np.ndarray | None) -> str | None:
    """Why a submit of ``points`` for ``action`` would be refused (the first point off the
    garment by its name), or None when the store's checks accept it: the store's own check,
    run once."""
    try:
        questions.checked_answer(parse_annotation({"action": action, "action_points": points}), sample.prediction, cloud)
    except InvalidInput as error:
        return str(error)
    return None


def suggested_points(sample: Sample, cloud: np.ndarray | None) -> tuple[dict[str, list[list[float]]], dict[str, str]]:
    """What the "accept the model's points" key may fill in, per action type, and why the
    model's points of the other action types are withheld: only points the server accepts
    are offered, so accept -> submit is never refused."""
    offered: dict[str, list[list[float]]] = {}
    withheld: dict[str, str] = {}
    for action, points in _model_points(sample).items():
        problem = refusal(sample, action, points, cloud)
        if problem is None:
            offered[action] = points
        else:
            withheld[action] = _withheld_words(action, points, cloud) or problem
    return offered, withheld


def _withheld_words(action: str, points: list[list[float]], cloud: np.ndarray | None) -> str | None:
    """Why the model's points for ``action`` are not offered, as a person reads it: the first
    point off the garment by its name and distance, without the coordinates a script's refusal
    carries; None when no point is off the garment (another rule refused them)."""
    if cloud is None:
        return None
    answer_action = AnnotationAction(action)
    problems = questions.point_problems(points, cloud, questions.table_targets(answer_action))
    for name, problem in zip(POINT_NAMES[answer_action], problems):
        if problem is not None:
            return f"its {name.replace('_', ' ')} is {problem}"
    return None


def wanted_arrays(known: Iterable[str], default: str) -> list[str]:
    """The arrays the query's ``?arrays=`` names (comma-separated, ``default`` when it is
    absent), or InvalidInput naming those not in ``known``."""
    wanted = [name for name in request.args.get("arrays", default).split(",") if name]
    unknown = sorted(set(wanted) - set(known))
    if unknown:
        raise InvalidInput(f"unknown array {', '.join(unknown)}; choose from {', '.join(known)}")
    return wanted


@bp.get("/sample")
@role_required(*ANNOTATORS)
def sample():
    """The leased sample: its cloud, the executed action, the model's prediction, the
    comparisons to judge (same for every call with this lease) and the suggested points. All
    but the lease's own fields is built once per sample and process (``app.sample_cache``)."""
    wanted = wanted_arrays(WIRE_ARRAYS, "xyz,rgb")
    lease, row = leased_sample(request.headers.get("X-Lease-Token", ""))
    payload = sample_payloads(current_app).get((row.id, tuple(wanted)), lambda: _sample_payload(row, wanted))
    return jsonify(
        **payload,
        lease_id=lease.id,
        comparisons=questions.questions_for(row.prediction, lease.id),
        lease_expires_at=lease.expires_at.isoformat(),
    )


def _sample_payload(row: Sample, wanted: list[str]) -> dict[str, Any]:
    """What ``/api/sample`` says of a sample whoever leased it: everything but the lease's
    id, expiry and the comparisons drawn for that lease."""
    # the cloud is read for the checks of the offered points even when it is not sent
    checked = ["xyz"] if "xyz" in row.blobs and "xyz" not in wanted else []
    arrays = load_arrays(cached_arrays(current_app), row, [*wanted, *checked])
    offered, withheld = suggested_points(row, arrays.get("xyz"))
    return {
        "sample_id": row.id,
        "episode_id": row.episode_id,  # the number the round page, the console and the logs give it
        "round_id": row.episode.round_id,
        "episode_index": row.episode.index,  # its place in the round (the round page's "#")
        "step": row.step,
        "category": row.episode.garment.category.value,
        "arrays": {name: _wire(arrays[name], WIRE_ARRAYS[name]) for name in wanted},
        "executed": {
            "action_type": row.action_type.value if row.action_type is not None else None,
            "action_points": row.action_points or [],
            "exploratory": row.exploratory,
            "fallback": row.fallback,
        },
        "prediction": row.prediction,
        "comparisons_note": questions.why_no_comparisons(row.prediction),
        "candidate_words": [nocs_words(nocs) for nocs in (row.prediction or {}).get("candidates_nocs") or []],
        "suggested_points": offered,
        "withheld_points": withheld,
    }


@bp.post("/check")
@role_required(*ANNOTATORS)
def check():
    """What the store would say of an action and its points for the leased sample before they
    are submitted: why it would refuse them (None when it accepts), and for a fling pair why
    best-vs-all is not asked (None when it is), so the page skips that question."""
    body = _body()
    _, row = leased_sample(_text(body, "token"))
    action, points = _text(body, "action"), body.get("points")
    cloud = load_arrays(cached_arrays(current_app), row, ["xyz"])["xyz"] if "xyz" in row.blobs else None
    problem = refusal(row, action, points, cloud)
    unasked = None
    if problem is None and action == AnnotationAction.fling.value:
        unasked = questions.why_best_vs_all_unasked(row.prediction, points)
    return jsonify(refusal=problem, best_vs_all_unasked=unasked)


@bp.post("/submit")
@role_required(*ANNOTATORS)
def submit():
    """Record the answer for a leased sample; a retry with the same idempotency key returns
    the first answer and writes nothing."""
    body = _body()
    token, key = _text(body, "token"), _text(body, "idempotency_key")
    db = database()
    earlier = annotation_by_key(db, current_user.id, key)
    annotation = submit_annotation(db, cached_arrays(current_app), token, current_user.id, body.get("annotation"), key)
    return jsonify(
        annotation_id=annotation.id,
        sample_id=annotation.sample_id,
        comparisons=len(annotation.comparisons),
        repeated=earlier is not None,
        progress=progress(current_user.id),
    )


def _viewer():
    viewer = current_app.extensions.get("foldloop.viewer")
    if viewer is None:
        raise NotFound("this web process runs no 3D view")
    return viewer


def _show_in_view(view_id: str, token: str) -> None:
    """Put the lease's sample in the caller's 3D view (only theirs: the view checks its owner).
    A judgement's update within LEASE_CHECK_S of the last look-up of that lease looks up
    nothing (``Viewer.shows_lease``)."""
    viewer = _viewer()
    if viewer.shows_lease(view_id, current_user.id, token):
        return
    viewer.check_owner(view_id, current_user.id)
    lease = live_lease(token, current_user.id)
    if viewer.sample_of(view_id) != lease.sample_id:
        _show_sample(view_id, lease.sample_id)
    viewer.lease_checked(view_id, current_user.id, token)


def _show_sample(view_id: str, sample_id: int) -> None:
    """Put a sample the caller holds a live lease on in their 3D view."""
    row = _sample_of(sample_id)
    arrays = load_arrays(cached_arrays(current_app), row, ["xyz", "rgb"])
    prediction = prediction_of(row)
    candidates = np.zeros((0, 3), np.float32) if prediction is None else prediction.candidates_xyz
    _viewer().show(view_id, current_user.id, row.id, arrays["xyz"], arrays["rgb"], candidates)


@bp.get("/view/<view_id>")
@role_required(*ANNOTATORS)
def view_state(view_id: str):
    return jsonify(_viewer().state(view_id, current_user.id))


@bp.post("/view/<view_id>")
@role_required(*ANNOTATORS)
def view_update(view_id: str):
    """Show the lease's sample (when it changed) and what the page is asking about."""
    from app.viewer import parse_overlay

    body = _body()
    overlay = parse_overlay(body.get("overlay") or {})
    _show_in_view(view_id, _text(body, "token"))
    return jsonify(_viewer().set_overlay(view_id, current_user.id, overlay))
