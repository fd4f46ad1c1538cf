"""Who did what to which object: one row per operator or admin action, written in the same
transaction as the change it describes."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from store.models import AuditEvent


def record(
    session: Session,
    actor: str,
    action: str,
    object_type: str,
    object_id: object = None,
    *,
    user_id: int | None = None,
    **details: Any,
) -> AuditEvent:
    event = AuditEvent(
        actor=actor,
        user_id=user_id,
        action=action,
        object_type=object_type,
        object_id=None if object_id is None else str(object_id),
        details=details,
    )
    session.add(event)
    return event
