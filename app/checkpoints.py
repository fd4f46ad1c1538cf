"""The checkpoints page: every version with its training summary and validation metrics, the
one current per garment category, and the operator's levers (publish a candidate, reject it,
make an older published one current again, retire one). Each lever is a store operation that
writes an audit event; the page lists those events.
"""

from __future__ import annotations

from typing import Any

from flask import Blueprint, jsonify, render_template, url_for
from sqlalchemy import select

from app import database
from app.auth import role_required
from app.errors import wants_json
from app.replies import actor, done, posted, refused
from store import checkpoints as store_checkpoints
from store.db import Database
from store.enums import GarmentCategory
from store.errors import FoldLoopError, InvalidInput
from store.models import AuditEvent, Checkpoint, CurrentCheckpoint

bp = Blueprint("checkpoints", __name__, url_prefix="/checkpoints")

EVENTS_SHOWN = 50




def checkpoint_dict(checkpoint: Checkpoint, current: bool) -> dict[str, Any]:
    return {
        "version": checkpoint.version,
        "category": checkpoint.category.value,
        "status": checkpoint.status.value,
        "current": current,
        "parent_version": checkpoint.parent_version,
        "config_name": checkpoint.config_name,
        "blob_size": checkpoint.blob_size,
        "training_summary": checkpoint.training_summary,
        "validation_metrics": checkpoint.validation_metrics,
        "created_at": checkpoint.created_at.isoformat(),
        "published_at": checkpoint.published_at.isoformat() if checkpoint.published_at else None,
    }


def checkpoints_snapshot(db: Database) -> dict[str, Any]:
    """All versions (newest first), the current one per category, and the audit trail."""
    with db.session() as session:
        pointers = list(session.scalars(select(CurrentCheckpoint).order_by(CurrentCheckpoint.category)))
        current_ids = {pointer.checkpoint_id for pointer in pointers}
        versions = session.scalars(select(Checkpoint).order_by(Checkpoint.version.desc()))
        events = session.scalars(
            select(AuditEvent)
            .where(AuditEvent.object_type == "checkpoint")
            .order_by(AuditEvent.id.desc())
            .limit(EVENTS_SHOWN)
        )
        return {
            "checkpoints": [checkpoint_dict(c, c.id in current_ids) for c in versions],
            "current": {p.category.value: {"version": p.checkpoint.version, "since": p.since.isoformat()} for p in pointers},
            "events": [
                {"at": e.at.isoformat(timespec="seconds"), "actor": e.actor, "action": e.action,
                 "version": e.object_id, "details": e.details}
                for e in events
            ],
        }


@bp.get("/")
@role_required("operator", "admin")
def index():
    snapshot = checkpoints_snapshot(database())
    if wants_json():
        return jsonify(snapshot)
    return render_template("checkpoints/index.html", **snapshot)


def _publish(version: int) -> str:
    checkpoint = store_checkpoints.publish_checkpoint(database(), version, **actor())
    return f"Checkpoint v{version} published; it is now current for {checkpoint.category.value}."


def _make_current(version: int) -> str:
    checkpoint = store_checkpoints.rollback(database(), version, **actor())
    return f"Checkpoint v{version} is current again for {checkpoint.category.value}."


def _retire(version: int) -> str:
    store_checkpoints.retire_checkpoint(database(), version, **actor())
    return f"Checkpoint v{version} retired."


def _reject(version: int) -> str:
    reason = str(posted().get("reason", "")).strip()
    if not reason:
        raise InvalidInput("say why the checkpoint is rejected")
    store_checkpoints.reject_checkpoint(database(), version, reason=reason[:500], **actor())
    return f"Checkpoint v{version} rejected."


@bp.post(f"/train-now/<any({', '.join(c.value for c in GarmentCategory)}):category>")
@role_required("operator", "admin")
def train_now(category: str):
    """Ask the learner to fine-tune the category's current checkpoint at its next look."""
    back = url_for("checkpoints.index")
    try:
        store_checkpoints.request_training(database(), GarmentCategory(category), **actor())
    except FoldLoopError as error:
        return refused(error, back)
    return done(f"The learner will train {category} at its next look.", back, category=category)


_ACTIONS = {"publish": _publish, "make-current": _make_current, "retire": _retire, "reject": _reject}


@bp.post("/<int:version>/<any(publish, 'make-current', retire, reject):verb>")
@role_required("operator", "admin")
def change(version: int, verb: str):
    """Publish (promote a candidate), make current (roll back to a published one), retire or
    reject a checkpoint."""
    back = url_for("checkpoints.index")
    try:
        message = _ACTIONS[verb](version)
    except FoldLoopError as error:
        return refused(error, back)
    return done(message, back, checkpoint={"version": version, "action": verb})
