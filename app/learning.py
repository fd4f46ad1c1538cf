"""What the operator sees of learning: per checkpoint, the training loss by term, the held-out
scores (preference and action-type accuracy) and the simulation evaluation, against the
annotations the checkpoint was trained on. Read from the checkpoints' training summaries and
validation metrics, which the learner writes (``learner/daemon.py``, ``learner/pretrain.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sqlalchemy import select

from app import plots
from store.db import Database
from store.enums import CheckpointStatus
from store.models import Checkpoint

# the loss terms plotted (as the learner names them: source/term), when a checkpoint has them;
# scorer/last is the preference loss at the end of the scorer pass (learner/scorer.py)
LOSS_TERMS = ("demo/total", "feedback/total", "feedback/preference", "scorer/last", "feedback/classification",
              "demo/nocs", "demo/classification", "demo/variety_nocs", "demo/action_points")
# held-out feedback scores and simulation scores, all fractions in [0, 1]
SCORE_SERIES = {"preference accuracy": ("scores", "preference_accuracy"),
                "action accuracy": ("scores", "action_accuracy"),
                "sim coverage after unfolding": ("sim", "coverage_after_unfolding"),
                "sim IoU after unfolding": ("sim", "iou_after_unfolding"),
                "sim success rate": ("sim", "success_rate")}


@dataclass(frozen=True)
class Point:
    """One trained checkpoint on the learning curve."""

    version: int
    status: str
    annotations: int
    losses: dict[str, float] = field(default_factory=dict)
    scores: dict[str, float | None] = field(default_factory=dict)


def learning_curve(db: Database) -> list[Point]:
    """Checkpoints the learner trained (they have a training summary with losses), by version."""
    with db.session() as session:
        rows = session.scalars(select(Checkpoint).order_by(Checkpoint.version))
        points = []
        for c in rows:
            summary, metrics = c.training_summary or {}, c.validation_metrics or {}
            if "losses" not in summary:
                continue
            scores = {name: (metrics.get(group) or {}).get(key) for name, (group, key) in SCORE_SERIES.items()}
            points.append(Point(c.version, c.status.value, int(summary.get("annotations", 0)),
                                {k: float(v) for k, v in summary["losses"].items()}, scores))
        return points


def _labels(points: list[Point]) -> list[str]:
    marks = {CheckpointStatus.rejected.value: " ✗", CheckpointStatus.retired.value: " ↩"}
    return [f"v{p.version}{marks.get(p.status, '')}" for p in points]


def loss_plot(db: Database) -> str:
    points = learning_curve(db)
    terms = [t for t in LOSS_TERMS if any(t in p.losses for p in points)]
    return plots.lines("Training loss by term, per checkpoint", [p.annotations for p in points],
                       {t: [p.losses.get(t) for p in points] for t in terms}, xlabel="annotations used",
                       ylabel="mean loss over the training (log)", point_labels=_labels(points), log_y=True,
                       empty_message="no checkpoint trained by the learner yet")


def score_plot(db: Database) -> str:
    points = learning_curve(db)
    return plots.lines("Held-out and simulation scores, per checkpoint (✗ rejected, ↩ rolled back)",
                       [p.annotations for p in points],
                       {name: [p.scores.get(name) for p in points] for name in SCORE_SERIES},
                       xlabel="annotations used", ylabel="fraction", point_labels=_labels(points), ylim=(0.0, 1.05),
                       empty_message="no checkpoint trained by the learner yet")
