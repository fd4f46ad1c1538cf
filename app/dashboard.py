"""The dashboard: how the robot and the annotators are doing, as plots people would rather
look at than read. Coverage and success per round and per checkpoint (finished episodes
only: aborted ones say nothing about the policy), annotations per hour, and each annotator's
throughput with their median seconds per sample.

Each plot is its own SVG URL (``<img>`` on the page, cached by the browser, unable to run
script); the page's data is also served as JSON to ``Accept: application/json``.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, Literal

from flask import Blueprint, Response, abort, jsonify, render_template
from sqlalchemy import Float, case, func, select

from app import database, learning, plots
from app.auth import role_required
from app.errors import wants_json
from app.stats import median_seconds
from store.db import Database
from store.enums import EpisodeStatus
from store.models import Annotation, Episode, User, utcnow

bp = Blueprint("dashboard", __name__, url_prefix="/dashboard")

HOURS_SHOWN = 48
THROUGHPUT_DAYS = 7
FINISHED = (EpisodeStatus.succeeded, EpisodeStatus.failed)




@dataclass(frozen=True)
class Outcome:
    """Finished episodes of one round or one checkpoint version."""

    label: str
    episodes: int
    coverage: float | None
    success_rate: float | None


def outcomes(db: Database, by: Literal["round", "checkpoint"]) -> list[Outcome]:
    """Mean final coverage and success rate of finished episodes, per round or per the
    checkpoint version the episode ran (in id / version order)."""
    key = Episode.round_id if by == "round" else Episode.checkpoint_version
    success = func.avg(case((Episode.success.is_(True), 1.0), else_=0.0).cast(Float))
    statement = (
        select(key, func.count(Episode.id), func.avg(Episode.final_coverage), success)
        .where(Episode.status.in_(FINISHED))
        .group_by(key)
        .order_by(key)
    )
    with db.session() as session:
        rows = session.execute(statement).all()
    name = (lambda value: f"round {value}") if by == "round" else (lambda value: "none" if value is None else f"v{value}")
    return [Outcome(name(value), count, coverage, rate) for value, count, coverage, rate in rows]


def annotations_per_hour(db: Database, hours: int = HOURS_SHOWN, now: dt.datetime | None = None) -> tuple[list[dt.datetime], list[int]]:
    """The starts of the last ``hours`` whole hours (UTC) and how many annotations each got."""
    end = (now or utcnow()).replace(minute=0, second=0, microsecond=0) + dt.timedelta(hours=1)
    starts = [end - dt.timedelta(hours=hours - i) for i in range(hours)]
    with db.session() as session:
        times = session.scalars(select(Annotation.created_at).where(Annotation.created_at >= starts[0]))
        per_hour = Counter(time.replace(minute=0, second=0, microsecond=0) for time in times)
    return starts, [per_hour[start] for start in starts]


@dataclass(frozen=True)
class Throughput:
    username: str
    annotations: int
    median_seconds: float | None


def throughput(db: Database, days: int = THROUGHPUT_DAYS, now: dt.datetime | None = None) -> list[Throughput]:
    """Annotations per annotator in the last ``days`` days, with median seconds per sample."""
    since = (now or utcnow()) - dt.timedelta(days=days)
    with db.session() as session:
        rows = session.execute(
            select(User.username, Annotation.seconds_spent)
            .join(User, User.id == Annotation.user_id)
            .where(Annotation.created_at >= since)
        ).all()
    seconds: dict[str, list[float | None]] = {}
    for username, spent in rows:
        seconds.setdefault(username, []).append(spent)
    return [Throughput(name, len(values), median_seconds(values)) for name, values in sorted(seconds.items())]


def _outcome_plot(title: str, rows: list[Outcome], empty: str) -> str:
    return plots.grouped_bars(
        title,
        [row.label for row in rows],
        {"mean final coverage": [row.coverage for row in rows], "success rate": [row.success_rate for row in rows]},
        ylabel="fraction",
        ylim=(0.0, 1.0),
        notes=[f"n={row.episodes}" for row in rows],
        empty_message=empty,
    )


def _rounds_plot(db: Database) -> str:
    return _outcome_plot("Coverage and success per round", outcomes(db, "round"), "no finished episodes yet")


def _checkpoints_plot(db: Database) -> str:
    return _outcome_plot("Coverage and success per checkpoint", outcomes(db, "checkpoint"), "no finished episodes yet")


def _annotations_plot(db: Database) -> str:
    starts, counts = annotations_per_hour(db)
    return plots.hourly_counts(f"Annotations per hour, last {HOURS_SHOWN} h", starts, counts,
                               empty_message=f"no annotations in the last {HOURS_SHOWN} hours")


def _throughput_plot(db: Database) -> str:
    rows = throughput(db)
    return plots.grouped_bars(
        f"Annotator throughput, last {THROUGHPUT_DAYS} days",
        [row.username for row in rows],
        {"annotations": [row.annotations for row in rows]},
        ylabel="annotations",
        notes=["median –" if row.median_seconds is None else f"median {row.median_seconds:.0f} s" for row in rows],
        empty_message=f"no annotations in the last {THROUGHPUT_DAYS} days",
    )


PLOTS = {
    "rounds": _rounds_plot,
    "checkpoints": _checkpoints_plot,
    "learning-losses": learning.loss_plot,
    "learning-scores": learning.score_plot,
    "annotations": _annotations_plot,
    "throughput": _throughput_plot,
}


def dashboard_data(db: Database) -> dict[str, Any]:
    starts, counts = annotations_per_hour(db)
    return {
        "rounds": [asdict(row) for row in outcomes(db, "round")],
        "checkpoints": [asdict(row) for row in outcomes(db, "checkpoint")],
        "annotations_per_hour": [{"hour": start.isoformat(), "annotations": count} for start, count in zip(starts, counts)],
        "throughput": [asdict(row) for row in throughput(db)],
        "learning": [asdict(point) for point in learning.learning_curve(db)],
    }


@bp.get("/")
@role_required("operator", "admin")
def index():
    if wants_json():
        return jsonify(dashboard_data(database()))
    return render_template("dashboard/index.html", plots=list(PLOTS))


@bp.get("/plots/<name>.svg")
@role_required("operator", "admin")
def plot(name: str):
    if name not in PLOTS:
        abort(404, f"no plot named {name!r}; plots: {', '.join(PLOTS)}")
    response = Response(PLOTS[name](database()), mimetype="image/svg+xml")
    response.headers["Cache-Control"] = "private, max-age=30"
    return response
