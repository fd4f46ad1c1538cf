"""Exam and agreement (admins only): mark samples gold with a reference annotation, ask for
overlapping annotators on a share of the queue, and read per annotator how far they agree with
the references and with each other (``app.stats`` says how each figure is computed).

The flag thresholds are a setting (``EXAM_THRESHOLDS`` in the app config, a dict of
``app.stats.Thresholds`` fields); the page's threshold form overrides them for one view.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from flask import Blueprint, current_app, jsonify, render_template, request, url_for
from sqlalchemy import func, select

from app import database
from app.auth import role_required
from app.errors import wants_json
from app.replies import actor, done, posted, refused
from app.stats import Thresholds, annotator_report
from store import gold
from store.db import Database
from store.errors import FoldLoopError, InvalidInput
from store.models import Annotation, Sample

bp = Blueprint("exam", __name__, url_prefix="/exam")

RECENT_SHOWN = 30




def thresholds_in_force(overrides: Mapping[str, Any]) -> Thresholds:
    """The configured thresholds with the non-empty ``overrides`` (a form) applied."""
    values = dict(current_app.config.get("EXAM_THRESHOLDS", {}))
    values.update({key: value for key, value in overrides.items() if str(value).strip()})
    try:
        return Thresholds.from_mapping(values)
    except ValueError as error:
        raise InvalidInput(str(error)) from None


def exam_snapshot(db: Database, thresholds: Thresholds) -> dict[str, Any]:
    """Gold samples, overlap progress, recent annotations to pick references from, and the
    per-annotator report."""
    with db.session() as session:
        answered = (
            select(Annotation.sample_id, func.count(Annotation.id).label("answers"))
            .group_by(Annotation.sample_id)
            .subquery()
        )
        gold_rows = session.execute(
            select(Sample.id, Sample.episode_id, Sample.step, Sample.gold_annotation_id,
                   func.coalesce(answered.c.answers, 0))
            .outerjoin(answered, answered.c.sample_id == Sample.id)
            .where(Sample.is_gold.is_(True))
            .order_by(Sample.id)
        ).all()
        references = {a.id: a for a in session.scalars(select(Annotation).where(Annotation.id.in_([r[3] for r in gold_rows])))}
        overlap = session.execute(
            select(func.count(Sample.id), func.coalesce(func.sum(Sample.annotations_done), 0),
                   func.coalesce(func.sum(Sample.annotations_needed), 0))
            .where(Sample.is_gold.is_(False), Sample.annotations_needed >= 2)
        ).one()
        recent = session.scalars(select(Annotation).order_by(Annotation.id.desc()).limit(RECENT_SHOWN))
        gold_ids = {row[0] for row in gold_rows}
        return {
            "gold": [
                {"sample_id": sample_id, "episode_id": episode_id, "step": step, "reference_id": reference_id,
                 "reference_by": references[reference_id].user.username, "reference_action": references[reference_id].action.value,
                 "answers": answers}
                for sample_id, episode_id, step, reference_id, answers in gold_rows
            ],
            "overlap": {"samples": overlap[0], "answers_done": int(overlap[1]), "answers_needed": int(overlap[2])},
            "recent": [
                {"id": a.id, "sample_id": a.sample_id, "by": a.user.username, "action": a.action.value,
                 # the pairs the annotator judged, apart from the comparisons the server derives from a
                 # best-vs-all answer (one per predicted pair): 16 judged, not 33
                 "comparisons": sum(1 for c in a.comparisons if c.get("source", "ranking") == "ranking"),
                 "best_vs_all": sum(1 for c in a.comparisons if c.get("source") == "best_vs_all"),
                 "created_at": a.created_at.isoformat(timespec="seconds"),
                 "sample_is_gold": a.sample_id in gold_ids}
                for a in recent
            ],
            "annotators": [stats.to_dict() for stats in annotator_report(db, thresholds)],
            "thresholds": vars(thresholds),
        }


@bp.get("/")
@role_required("admin")
def index():
    snapshot = exam_snapshot(database(), thresholds_in_force(request.args))
    if wants_json():
        return jsonify(snapshot)
    return render_template("exam/index.html", **snapshot)


def _whole(data: Mapping[str, Any], name: str, default: Any = None) -> int | None:
    value = data.get(name, default)
    if value is None or str(value).strip() == "":
        return None
    try:
        return int(str(value).strip())
    except ValueError:
        raise InvalidInput(f"{name} must be a whole number, got {value!r}") from None


@bp.post("/gold")
@role_required("admin")
def mark():
    back = url_for("exam.index")
    data = posted()
    try:
        sample_id, annotation_id = _whole(data, "sample_id"), _whole(data, "annotation_id")
        if sample_id is None or annotation_id is None:
            raise InvalidInput("give the sample id and the id of its reference annotation")
        gold.mark_gold(database(), sample_id, annotation_id, **actor())
    except FoldLoopError as error:
        return refused(error, back)
    return done(f"Sample {sample_id} is gold; annotation {annotation_id} is its reference.", back,
                sample={"id": sample_id, "is_gold": True, "gold_annotation_id": annotation_id})


@bp.post("/gold/<int:sample_id>/unmark")
@role_required("admin")
def unmark(sample_id: int):
    back = url_for("exam.index")
    try:
        gold.unmark_gold(database(), sample_id, **actor())
    except FoldLoopError as error:
        return refused(error, back)
    return done(f"Sample {sample_id} is no longer gold.", back, sample={"id": sample_id, "is_gold": False})


@bp.post("/overlap")
@role_required("admin")
def overlap():
    back = url_for("exam.index")
    data = posted()
    try:
        try:
            fraction = float(data.get("fraction", ""))
        except (TypeError, ValueError):
            raise InvalidInput(f"fraction must be a number within (0, 1], got {data.get('fraction')!r}") from None
        annotators = _whole(data, "annotators")
        annotators = 2 if annotators is None else annotators
        chosen = gold.require_overlap(database(), fraction, annotators=annotators, seed=_whole(data, "seed"), **actor())
    except FoldLoopError as error:
        return refused(error, back)
    return done(f"{len(chosen)} waiting samples now need {annotators} annotators each.", back, samples=chosen)
