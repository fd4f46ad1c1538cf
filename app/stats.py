"""How far each annotator can be trusted: gold accuracy, agreement with the others, speed.

Comparisons are matched across annotators by the two candidate pairs they name, whatever
order they were stored or shown in: a pair is an unordered set of two candidate indices, and a
comparison stored the other way round has its "first/second better" label flipped. Best-vs-all
comparisons name the annotator's own pair (no candidate indices), so they cannot be matched
and take no part here.

Labels: ``first_better``, ``second_better`` and ``equal`` are the three categories of Cohen's
kappa (a tie is a judgement of its own, not half a win). ``cant_tell`` is a refusal to judge,
not a category: an item that either side labelled ``cant_tell`` is left out of agreement and
kappa (the learner leaves such comparisons out as well), and each annotator's share of
``cant_tell`` answers is reported beside their agreement, so refusing to judge cannot hide a
low agreement unnoticed.

Point error compares points in their stored order (left grasp, right grasp[, left place,
right place]), since swapping the arms is a different action; it is only measured where the
action type matches the reference.
"""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from sqlalchemy import select

from store.db import Database
from store.enums import ComparisonLabel
from store.models import Annotation, Sample, User
from store.standing import standing

# the categories of Cohen's kappa; ComparisonLabel.cant_tell is deliberately not one of them
KAPPA_LABELS: tuple[str, ...] = (
    ComparisonLabel.first_better.value,
    ComparisonLabel.second_better.value,
    ComparisonLabel.equal.value,
)
CANT_TELL = ComparisonLabel.cant_tell.value
_FLIPPED = {"first_better": "second_better", "second_better": "first_better"}

PairKey = tuple[tuple[int, int], tuple[int, int]]


def cohen_kappa(pairs: Sequence[tuple[str, str]], categories: Sequence[str] = KAPPA_LABELS) -> float | None:
    """Cohen's kappa of two raters' labels on the same items, ``(rater A, rater B)`` per item:
    (p_o - p_e) / (1 - p_e). None when there are no items, or when both raters used one and
    the same category throughout (p_e = 1, kappa is undefined)."""
    unknown = {label for pair in pairs for label in pair} - set(categories)
    if unknown:
        raise ValueError(f"labels {sorted(unknown)} are not kappa categories {list(categories)}")
    n = len(pairs)
    if n == 0:
        return None
    observed = sum(a == b for a, b in pairs) / n
    first, second = Counter(a for a, _ in pairs), Counter(b for _, b in pairs)
    expected = sum(first[c] * second[c] for c in categories) / (n * n)
    if expected == 1.0:
        return None
    return (observed - expected) / (1.0 - expected)


def comparison_labels(comparisons: Iterable[Mapping[str, Any]]) -> dict[PairKey, str]:
    """One annotation's comparisons as {canonical pair of pairs: label}; see the module
    docstring for the canonical order. The first judgement of a repeated item counts."""
    labels: dict[PairKey, str] = {}
    for comparison in comparisons:
        first, second = comparison["first"].get("candidates"), comparison["second"].get("candidates")
        if first is None or second is None:
            continue  # best-vs-all: the annotator's own pair is not a candidate pair
        a, b = tuple(sorted(first)), tuple(sorted(second))
        label = comparison["label"]
        if a == b:
            continue
        if a > b:
            a, b, label = b, a, _FLIPPED.get(label, label)
        labels.setdefault((a, b), label)
    return labels


@dataclass
class Pairing:
    """Labels two annotations gave the same items, with the ``cant_tell`` items counted apart."""

    pairs: list[tuple[str, str]] = field(default_factory=list)
    cant_tell: int = 0

    def add(self, mine: Mapping[PairKey, str], theirs: Mapping[PairKey, str]) -> None:
        for key in mine.keys() & theirs.keys():
            if CANT_TELL in (mine[key], theirs[key]):
                self.cant_tell += 1
            else:
                self.pairs.append((mine[key], theirs[key]))

    def agreement(self) -> float | None:
        return sum(a == b for a, b in self.pairs) / len(self.pairs) if self.pairs else None


def point_error_cm(points: Sequence[Sequence[float]], reference: Sequence[Sequence[float]]) -> float:
    """Mean distance in cm between corresponding world-frame points (metres), (n, 3) each."""
    mine, theirs = np.asarray(points, dtype=float), np.asarray(reference, dtype=float)
    if mine.ndim != 2 or mine.shape[1] != 3 or mine.shape != theirs.shape or len(mine) == 0:
        raise ValueError(f"point error needs two (n, 3) arrays with n > 0, got {mine.shape} and {theirs.shape}")
    return float(np.linalg.norm(mine - theirs, axis=1).mean() * 100.0)  # (n,) metres -> mean, cm


def median_seconds(values: Iterable[float | None]) -> float | None:
    known = [value for value in values if value is not None]
    return statistics.median(known) if known else None


@dataclass(frozen=True)
class Thresholds:
    """Below (or for point error, above) these an annotator is flagged for a closer look.
    Kappa 0.4 is the lower edge of "moderate" agreement (Landis and Koch)."""

    min_action_accuracy: float = 0.8
    max_point_error_cm: float = 5.0
    min_comparison_agreement: float = 0.7
    min_kappa: float = 0.4

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> Thresholds:
        """Thresholds from a settings dict or a form; unknown keys and non-numbers are refused."""
        names = {f.name for f in fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"unknown thresholds {sorted(unknown)}; known: {sorted(names)}")
        parsed: dict[str, float] = {}
        for name, value in values.items():
            try:
                parsed[name] = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"threshold {name} must be a number, got {value!r}") from None
            if not np.isfinite(parsed[name]) or parsed[name] < 0:
                raise ValueError(f"threshold {name} must be a finite number >= 0, got {value!r}")
        return cls(**parsed)


@dataclass
class AnnotatorStats:
    user_id: int
    username: str
    role: str
    annotations: int = 0
    gold_answered: int = 0
    gold_action_correct: int = 0
    point_errors_cm: list[float] = field(default_factory=list)
    gold_comparisons: Pairing = field(default_factory=Pairing)
    with_others: Pairing = field(default_factory=Pairing)
    comparisons_given: int = 0
    cant_tell_given: int = 0
    median_seconds: float | None = None
    flags: list[str] = field(default_factory=list)

    @property
    def action_accuracy(self) -> float | None:
        return self.gold_action_correct / self.gold_answered if self.gold_answered else None

    @property
    def point_error_cm(self) -> float | None:
        return float(np.mean(self.point_errors_cm)) if self.point_errors_cm else None

    @property
    def kappa(self) -> float | None:
        return cohen_kappa(self.with_others.pairs)

    @property
    def cant_tell_share(self) -> float | None:
        return self.cant_tell_given / self.comparisons_given if self.comparisons_given else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "user_id": self.user_id,
            "username": self.username,
            "role": self.role,
            "annotations": self.annotations,
            "gold_answered": self.gold_answered,
            "action_accuracy": self.action_accuracy,
            "point_error_cm": self.point_error_cm,
            "gold_comparisons": len(self.gold_comparisons.pairs),
            "gold_comparison_agreement": self.gold_comparisons.agreement(),
            "kappa": self.kappa,
            "kappa_items": len(self.with_others.pairs),
            "cant_tell_share": self.cant_tell_share,
            "median_seconds": self.median_seconds,
            "flags": self.flags,
        }


def flags_for(stats: AnnotatorStats, thresholds: Thresholds) -> list[str]:
    """Why this annotator needs a closer look; a measure with no data raises no flag."""
    checks = (
        (stats.action_accuracy, thresholds.min_action_accuracy, False, "gold action accuracy", "{:.0%}"),
        (stats.point_error_cm, thresholds.max_point_error_cm, True, "gold point error", "{:.1f} cm"),
        (stats.gold_comparisons.agreement(), thresholds.min_comparison_agreement, False,
         "gold comparison agreement", "{:.0%}"),
        (stats.kappa, thresholds.min_kappa, False, "kappa with others", "{:.2f}"),
    )
    found = []
    for value, limit, upper, name, shape in checks:
        if value is not None and (value > limit if upper else value < limit):
            found.append(f"{name} {shape.format(value)} {'>' if upper else '<'} {shape.format(limit)}")
    return found


def _current_annotations(db: Database) -> tuple[list[Annotation], dict[int, Annotation], dict[int, User]]:
    """Every annotation no other row supersedes, the gold references by sample, and users."""
    with db.session() as session:
        annotations = list(session.scalars(select(Annotation).where(standing()).order_by(Annotation.id)))
        gold = session.execute(
            select(Sample.id, Sample.gold_annotation_id).where(Sample.is_gold.is_(True))
        ).all()
        reference_rows = {a.id: a for a in session.scalars(select(Annotation).where(Annotation.id.in_([r for _, r in gold])))}
        references = {sample_id: reference_rows[reference_id] for sample_id, reference_id in gold}
        users = {user.id: user for user in session.scalars(select(User))}
    return annotations, references, users


def annotator_report(db: Database, thresholds: Thresholds = Thresholds()) -> list[AnnotatorStats]:
    """Per annotator (everyone with a current annotation): gold accuracy against the
    references, pooled Cohen's kappa with every other annotator of the same samples, median
    seconds per sample, and the flags ``thresholds`` raise. Sorted by username."""
    annotations, references, users = _current_annotations(db)
    by_sample: dict[int, list[Annotation]] = {}
    for annotation in annotations:
        by_sample.setdefault(annotation.sample_id, []).append(annotation)
    labels = {annotation.id: comparison_labels(annotation.comparisons) for annotation in annotations}
    report: dict[int, AnnotatorStats] = {}
    seconds: dict[int, list[float | None]] = {}
    for annotation in annotations:
        user = users[annotation.user_id]
        stats = report.setdefault(user.id, AnnotatorStats(user.id, user.username, user.role.value))
        stats.annotations += 1
        seconds.setdefault(user.id, []).append(annotation.seconds_spent)
        ranked = [c for c in annotation.comparisons if c.get("source", "ranking") == "ranking"]
        stats.comparisons_given += len(ranked)
        stats.cant_tell_given += sum(c["label"] == CANT_TELL for c in ranked)
        reference = references.get(annotation.sample_id)
        if reference is not None and reference.user_id != annotation.user_id:
            _score_gold(stats, annotation, reference)
        for other in by_sample[annotation.sample_id]:
            if other.user_id != annotation.user_id:
                stats.with_others.add(labels[annotation.id], labels[other.id])
    for user_id, stats in report.items():
        stats.median_seconds = median_seconds(seconds[user_id])
        stats.flags = flags_for(stats, thresholds)
    return sorted(report.values(), key=lambda stats: stats.username)


def _score_gold(stats: AnnotatorStats, answer: Annotation, reference: Annotation) -> None:
    stats.gold_answered += 1
    if answer.action is not reference.action:
        return
    stats.gold_action_correct += 1
    if answer.action_points and len(answer.action_points) == len(reference.action_points):
        stats.point_errors_cm.append(point_error_cm(answer.action_points, reference.action_points))
    stats.gold_comparisons.add(comparison_labels(answer.comparisons), comparison_labels(reference.comparisons))
