"""The operator console: start collection rounds, pause, resume or abort them, and watch the
rounds, their episodes step by step, the workers' heartbeats and the annotation backlog.

Every view answers JSON to ``Accept: application/json`` (token-authenticated scripts
included) with the same data the page shows, and every action validates the same way for both.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

from flask import Blueprint, flash, jsonify, render_template, request, url_for
from sqlalchemy import func, select

from app import database
from app.auth import role_required
from app.errors import wants_json
from app.replies import actor, done, posted, posted_list, refused
from store import skips
from store.db import Database
from store.enums import Backend, CheckpointStatus, GarmentCategory, RoundPolicy, RoundStatus
from store.errors import FoldLoopError, InvalidInput, NotFound
from store.leasing import backlog
from store.models import Checkpoint, CollectionRound, Episode, Garment, Sample, WorkerHeartbeat, utcnow
from store.rounds import RoundSpec, change_round, start_round
from store.workers import requeue_silent

bp = Blueprint("operate", __name__, url_prefix="/operate")

# a worker silent for longer than this is shown as stale
HEARTBEAT_STALE_SECONDS = 60
WORKER_STOPPED = "stopped"  # the state a worker's last heartbeat gives when it stops cleanly (robot_worker.worker)
ROUNDS_SHOWN = 50
EPISODES_PER_PAGE = 20  # episodes on one page of a round
LIVE = frozenset(s.value for s in (RoundStatus.pending, RoundStatus.running, RoundStatus.paused))
# the form's words for each policy
POLICY_LABELS = {
    RoundPolicy.checkpoint: "UFONet from a checkpoint",
    RoundPolicy.expert: "scripted expert (simulator only): demonstrations",
}


def _choice(enum_class: type, value: Any, what: str, problems: list[str]) -> Any:
    try:
        return enum_class(value)
    except ValueError:
        problems.append(f"unknown {what} {value!r}; choose one of {', '.join(m.value for m in enum_class)}")
        return None


def _integer(value: Any, what: str, problems: list[str]) -> int | None:
    try:
        number = int(str(value).strip())
    except ValueError:
        problems.append(f"{what} must be a whole number, got {value!r}")
        return None
    return number


def _fraction(value: Any, what: str, problems: list[str]) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        problems.append(f"{what} must be a fraction within [0, 1] (0.05 is 5 %), got {value!r}")
        return None


def parse_round_spec(data: Mapping[str, Any], garment_ids: list[Any]) -> RoundSpec:
    """Turn the form's strings (or a script's JSON) into a round spec; InvalidInput lists every
    value that does not parse. The rules of a round are checked by ``start_round``."""
    problems: list[str] = []
    category = _choice(GarmentCategory, data.get("category"), "category", problems)
    backend = _choice(Backend, data.get("backend", Backend.sim.value), "backend", problems)
    policy = _choice(RoundPolicy, data.get("policy", RoundPolicy.checkpoint.value), "policy", problems)
    episodes = _integer(data.get("episodes", ""), "episodes", problems)
    exploration = _fraction(data.get("exploration_rate", 0.05), "exploration rate", problems)
    ids = [number for number in (_integer(g, "a garment id", problems) for g in garment_ids) if number is not None]
    checkpoint = str(data.get("checkpoint", "latest")).strip() or "latest"
    pinned = None if checkpoint == "latest" else _integer(checkpoint, 'checkpoint ("latest" or a version)', problems)
    if problems:
        raise InvalidInput("; ".join(problems))
    return RoundSpec(name=str(data.get("name", "")), category=category, garment_ids=ids, target_episodes=episodes,
                     backend=backend, policy=policy, pinned_checkpoint_version=pinned, exploration_rate=exploration,
                     require_published=True)


def round_dict(collection_round: CollectionRound, counts: Mapping[str, int]) -> dict[str, Any]:
    return {
        "id": collection_round.id,
        "name": collection_round.name,
        "category": collection_round.category.value,
        "status": collection_round.status.value,
        "target_episodes": collection_round.target_episodes,
        "episodes": dict(counts),
        "policy": collection_round.policy.value,
        "checkpoint": collection_round.pinned_checkpoint_version or "latest",
        "exploration_rate": collection_round.exploration_rate,
        "backend": collection_round.backend.value,
        "garments": [garment.name for garment in collection_round.garments],
        "created_at": collection_round.created_at.isoformat(),
    }


def _episode_counts(session: Any, round_ids: list[int]) -> dict[int, dict[str, int]]:
    counts: dict[int, dict[str, int]] = {round_id: {} for round_id in round_ids}
    rows = session.execute(
        select(Episode.round_id, Episode.status, func.count(Episode.id))
        .where(Episode.round_id.in_(round_ids))
        .group_by(Episode.round_id, Episode.status)
    )
    for round_id, status, count in rows:
        counts[round_id][status.value] = count
    return counts


def _heartbeats(session: Any, now: dt.datetime) -> list[dict[str, Any]]:
    rows = session.scalars(select(WorkerHeartbeat).order_by(WorkerHeartbeat.worker_id))
    return [
        {
            "worker_id": row.worker_id,
            "hostname": row.hostname,
            "state": row.state,
            "backend": row.backend.value if row.backend else None,
            "episode_id": row.episode_id,
            "step": row.step,
            "checkpoint_version": row.checkpoint_version,
            "message": row.message,
            "age_seconds": round((now - row.last_seen).total_seconds(), 1),
            # a worker that said it stopped (its last beat, on a clean exit) is not silent, it is gone
            "stopped": row.state == WORKER_STOPPED,
            "stale": row.state != WORKER_STOPPED and (now - row.last_seen).total_seconds() > HEARTBEAT_STALE_SECONDS,
        }
        for row in rows
    ]


def worker_command(backend: str) -> str:
    """The command that starts a worker for a backend (a lab's rig names its factory)."""
    if backend == Backend.rig.value:
        return "foldloop worker --backend rig --rig MODULE:FACTORY"
    return f"foldloop worker --backend {backend}"


def unserved_rounds(rounds: list[dict[str, Any]], workers: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Running rounds that no live worker can run, each with the command that starts one:
    after starting a round nothing visibly happens until a worker of its backend is alive."""
    alive = {worker["backend"] for worker in workers if not worker["stale"] and not worker["stopped"]}
    return [{"round_id": r["id"], "backend": r["backend"], "command": worker_command(r["backend"])}
            for r in rounds if r["status"] == RoundStatus.running.value and not alive & {r["backend"], None}]


def console_snapshot(db: Database) -> dict[str, Any]:
    """Everything the console page shows, as plain data. Episodes of workers silent too long
    are given back first (idempotent), so the page never shows a dead worker's episode running."""
    requeue_silent(db, actor="operator console")
    now = utcnow()
    with db.session() as session:
        rounds = list(session.scalars(select(CollectionRound).order_by(CollectionRound.id.desc()).limit(ROUNDS_SHOWN)))
        counts = _episode_counts(session, [r.id for r in rounds])
        shown, workers = [round_dict(r, counts[r.id]) for r in rounds], _heartbeats(session, now)
        return {
            "rounds": shown,
            "workers": workers,
            "unserved": unserved_rounds(shown, workers),
            "backlog": asdict(backlog(db)),
            "backlog_flagged": len(skips.flagged_samples(db)),
            "garments": [
                {"id": g.id, "name": g.name, "category": g.category.value, "split": g.split.value}
                for g in session.scalars(select(Garment).order_by(Garment.category, Garment.name))
            ],
            "checkpoints": [
                {"version": c.version, "category": c.category.value}
                for c in session.scalars(
                    select(Checkpoint).where(Checkpoint.status == CheckpointStatus.published).order_by(Checkpoint.version.desc())
                )
            ],
        }


def _render_console(form: Mapping[str, Any], garment_ids: list[str], status: int = 200):
    snapshot = console_snapshot(database())
    return (
        render_template("operate/index.html", live=LIVE, flag_after=skips.FLAG_AFTER,
                        stale_after=HEARTBEAT_STALE_SECONDS, form=form, chosen=set(garment_ids),
                        categories=list(GarmentCategory), backends=list(Backend), policies=POLICY_LABELS,
                        **snapshot),
        status,
    )


@bp.get("/")
@role_required("operator", "admin")
def index():
    if wants_json():
        return jsonify(console_snapshot(database()))
    return _render_console({}, [])


@bp.post("/rounds")
@role_required("operator", "admin")
def start():
    data = posted()
    garment_ids = posted_list(data, "garment_ids")
    try:
        collection_round = start_round(database(), parse_round_spec(data, garment_ids), **actor())
    except FoldLoopError as error:
        if wants_json():
            raise
        flash(str(error), "error")
        return _render_console(data, [str(g) for g in garment_ids], status=error.http_status)
    return done(f"Round {collection_round.id} ({collection_round.name}) started with "
                f"{collection_round.target_episodes} episodes.",
                url_for("operate.round_page", round_id=collection_round.id), status=201,
                round={"id": collection_round.id, "name": collection_round.name})


@bp.post("/rounds/<int:round_id>/<any(pause, resume, abort):verb>")
@role_required("operator", "admin")
def change(round_id: int, verb: str):
    back = url_for("operate.round_page", round_id=round_id)
    try:
        collection_round = change_round(database(), round_id, verb, **actor())
    except FoldLoopError as error:
        return refused(error, url_for("operate.index") if isinstance(error, NotFound) else back)
    return done(f"Round {round_id} is now {collection_round.status.value}.", back,
                round={"id": round_id, "status": collection_round.status.value})


def _add_skips(db: Database, steps: list[dict[str, Any]]) -> None:
    """Give each step the reasons annotators skipped it for and whether that flags it."""
    ids = [step["sample_id"] for step in steps]
    reasons, flagged = skips.skips_of(db, ids), skips.flagged_samples(db, ids)
    for step in steps:
        step["skips"] = reasons.get(step["sample_id"], [])
        step["flagged"] = step["sample_id"] in flagged


def round_detail(db: Database, round_id: int, page: int = 1) -> dict[str, Any]:
    """A round with one page of its episodes (EPISODES_PER_PAGE, in the round's order) and,
    per episode, each step's action and coverage: a round of a hundred episodes is not one
    table of a hundred rows. NotFound for a page past the last."""
    with db.session() as session:
        collection_round = session.get(CollectionRound, round_id)
        if collection_round is None:
            raise NotFound(f"no round {round_id}")
        total = session.scalar(select(func.count(Episode.id)).where(Episode.round_id == round_id))
        pages = max(1, -(-total // EPISODES_PER_PAGE))
        if not 1 <= page <= pages:
            raise NotFound(f"round {round_id} has {pages} page{'s' if pages != 1 else ''} of episodes, not page {page}")
        episodes = list(session.scalars(select(Episode).where(Episode.round_id == round_id).order_by(Episode.index)
                                        .offset((page - 1) * EPISODES_PER_PAGE).limit(EPISODES_PER_PAGE)))
        steps: dict[int, list[dict[str, Any]]] = {episode.id: [] for episode in episodes}
        rows = session.execute(
            select(Sample.id, Sample.episode_id, Sample.step, Sample.action_type, Sample.exploratory,
                   Sample.fallback, Sample.metrics_before, Sample.metrics_after)
            .where(Sample.episode_id.in_(list(steps)))
            .order_by(Sample.episode_id, Sample.step)
        )
        for sample_id, episode_id, step, action, exploratory, fallback, before, after in rows:
            steps[episode_id].append({
                "sample_id": sample_id, "step": step, "action": action.value if action else None,
                "exploratory": exploratory, "fallback": fallback,
                "coverage_before": (before or {}).get("coverage"), "coverage_after": (after or {}).get("coverage"),
            })
        logged = session.scalar(select(Sample.id).join(Episode, Episode.id == Sample.episode_id)
                                .where(Episode.round_id == round_id).limit(1)) is not None
        counts = _episode_counts(session, [round_id])[round_id]
        _add_skips(db, [step for episode_steps in steps.values() for step in episode_steps])
        shown = round_dict(collection_round, counts)
        first = (page - 1) * EPISODES_PER_PAGE
        return {
            "round": shown,
            "unserved": unserved_rounds([shown], _heartbeats(session, utcnow())),
            "logged_steps": logged,
            "pages": {"page": page, "pages": pages, "total": total, "first": first + 1 if total else 0,
                      "last": first + len(episodes)},
            "episodes": [
                {
                    "id": e.id, "index": e.index, "garment": e.garment.name, "status": e.status.value,
                    "worker_id": e.worker_id, "checkpoint_version": e.checkpoint_version,
                    "success": e.success, "final_coverage": e.final_coverage, "final_iou": e.final_iou,
                    "steps": steps[e.id],
                }
                for e in episodes
            ],
        }


@bp.get("/rounds/<int:round_id>")
@role_required("operator", "admin")
def round_page(round_id: int):
    page = request.args.get("page", "1")
    if not page.isdigit():
        raise InvalidInput(f"page must be a whole number from 1, got {page!r}")
    detail = round_detail(database(), round_id, int(page))
    if wants_json():
        return jsonify(detail)
    return render_template("operate/round.html", live=LIVE, flag_after=skips.FLAG_AFTER,
                           **detail)
