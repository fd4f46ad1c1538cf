"""Which fling-pair comparisons an annotator is asked, and what "my pair beats them all" means.

A fling pair is two of the model's K candidates, ordered (left, right) as the model scored them:
``r_ca[j][k]`` is the score of grasping candidate ``j`` with the left arm and ``k`` with the
right. Of each unordered pair only its better-scored orientation is offered. A pair is never
offered when its two points are closer than 0.15 m (the robot cannot fling it) or when it uses a
near-duplicate candidate (one within 2 cm of a lower-indexed candidate: comparing it would ask
the same question twice).

The paper annotates "16 comparisons from the top 20 % keypoint candidates ranked by R_CA". With
K = 8 the top 20 % of 28 pairs is 6 pairs, which make only 15 distinct comparisons, so the pool
is widened to the smallest top slice that makes 16 distinct comparisons; when the sample has too
few safe pairs for that, every distinct comparison is offered (fewer than 16).

The choice is a pure function of the prediction and a seed (the lease id), so the page, the API
and a retried request all see the same comparisons in the same on-screen order.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any, Literal

import numpy as np

from store.enums import ComparisonLabel
from store.errors import InvalidInput
from store.payloads import Comparison, Pair

COMPARISONS = 16
TOP_FRACTION = 0.2
UNSAFE_DISTANCE_M = 0.15
DUPLICATE_DISTANCE_M = 0.02

CandidatePair = tuple[int, int]


@dataclass(frozen=True)
class OfferedComparison:
    """A question for the annotator: ``first`` and ``second`` as stored, and which of them the
    page shows first (as pair "A")."""

    first: CandidatePair
    second: CandidatePair
    shown_first: Literal["first", "second"]

    def to_dict(self, candidates: np.ndarray) -> dict[str, Any]:
        return {
            "first": _pair(self.first, candidates).model_dump(mode="json"),
            "second": _pair(self.second, candidates).model_dump(mode="json"),
            "shown_first": self.shown_first,
        }


def candidates_of(prediction: dict[str, Any]) -> np.ndarray:
    """The (K, 3) world-frame fling candidates of a prediction dict."""
    candidates = np.asarray(prediction.get("candidates_xyz") or [], dtype=np.float64).reshape(-1, 3)
    if len(candidates) < 2:
        raise InvalidInput("this prediction has fewer than two fling candidates")
    return candidates


def _scores(prediction: dict[str, Any], k: int) -> np.ndarray:
    """(K, K) R_CA with missing entries (the diagonal) as -inf."""
    raw = prediction.get("r_ca")
    if raw is None:
        raise InvalidInput("this prediction has no R_CA scores")
    scores = np.array([[-math.inf if value is None else float(value) for value in row] for row in raw])
    if scores.shape != (k, k):
        raise InvalidInput(f"R_CA has shape {scores.shape}, expected ({k}, {k})")
    return np.nan_to_num(scores, nan=-math.inf)


def _duplicates(candidates: np.ndarray) -> set[int]:
    """Candidates within DUPLICATE_DISTANCE_M of a lower-indexed one."""
    distance = np.linalg.norm(candidates[:, None] - candidates[None], axis=-1)  # (K, K)
    return {k for k in range(len(candidates)) if (distance[k, :k] < DUPLICATE_DISTANCE_M).any()}


def ranked_pairs(prediction: dict[str, Any]) -> list[CandidatePair]:
    """Every pair the robot could fling, best R_CA first, each as its better orientation."""
    candidates = candidates_of(prediction)
    scores = _scores(prediction, len(candidates))
    skipped = _duplicates(candidates)
    unsafe = np.asarray(prediction.get("unsafe") or np.zeros(scores.shape, bool), dtype=bool)
    pairs: list[tuple[float, CandidatePair]] = []
    for j, k in combinations(range(len(candidates)), 2):
        if j in skipped or k in skipped or unsafe[j, k] or unsafe[k, j]:
            continue
        if np.linalg.norm(candidates[j] - candidates[k]) < UNSAFE_DISTANCE_M:
            continue
        score, pair = max((scores[j, k], (j, k)), (scores[k, j], (k, j)))
        pairs.append((score, pair))
    pairs.sort(key=lambda entry: (-entry[0], entry[1]))
    return [pair for _, pair in pairs]


def _pool_size(count: int) -> int:
    """Top 20 %, widened until the pool makes COMPARISONS distinct comparisons."""
    size = max(2, math.ceil(TOP_FRACTION * count))
    while size < count and size * (size - 1) // 2 < COMPARISONS:
        size += 1
    return min(size, count)


def choose_comparisons(prediction: dict[str, Any], seed: int | str) -> list[OfferedComparison]:
    """Up to 16 distinct comparisons between top-ranked pairs, in a random order, each shown
    first/second at random; the same seed always gives the same list."""
    ranked = ranked_pairs(prediction)
    pool = ranked[: _pool_size(len(ranked))]
    rng = random.Random(f"foldloop-comparisons:{seed}")
    questions = list(combinations(pool, 2))
    rng.shuffle(questions)
    return [
        OfferedComparison(first, second, rng.choice(("first", "second")))
        for first, second in questions[:COMPARISONS]
    ]


def _pair(pair: CandidatePair, candidates: np.ndarray) -> Pair:
    left, right = pair
    return Pair(xyz=(tuple(candidates[left]), tuple(candidates[right])), candidates=pair)


def best_vs_all(prediction: dict[str, Any], own: Sequence[Sequence[float]], answer: bool) -> list[Comparison]:
    """The comparisons a best-vs-all answer stands for. "Yes, my pair beats every predicted
    pair" is one comparison per flingable predicted pair with the annotator's pair (world
    frame, left then right) first and better; "no" says nothing about any single pair, so it
    yields nothing (recording it as "second better" was a bug in the authors' tool)."""
    if len(own) != 2:
        raise InvalidInput(f"a fling pair has 2 points, got {len(own)}")
    if not answer:
        return []
    candidates = candidates_of(prediction)
    mine = Pair(xyz=(tuple(own[0]), tuple(own[1])))
    return [
        Comparison(first=mine, second=_pair(pair, candidates), label=ComparisonLabel.first_better,
                   source="best_vs_all")
        for pair in ranked_pairs(prediction)
    ]
