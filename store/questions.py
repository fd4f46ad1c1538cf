"""The rules of an annotation: which fling-pair comparisons an annotator is asked, what a
best-vs-all answer stands for, and which answers a sample accepts.

They live in the store, beside ``submit_annotation`` which applies them, so every client (the
web page, a script, the simulated annotator, an import) is held to the same rules.

A fling pair is two of the model's K candidates, ordered (left, right) as the model scored them:
``r_ca[j][k]`` is the score of grasping candidate ``j`` with the left arm and ``k`` with the
right. Of each unordered pair only its better-scored orientation is offered. A pair is never
offered when its two points are closer than ``UNSAFE_PAIR_DISTANCE_M`` (the robot cannot fling
it) or when it uses a near-duplicate candidate (one within 2 cm of a lower-indexed candidate:
comparing it would ask the same question twice).

The paper annotates "16 comparisons from the top 20 % keypoint candidates ranked by R_CA". With
K = 8 the top 20 % of 28 pairs is 6 pairs, which make only 15 distinct comparisons, so the pool
is widened to the smallest top slice that makes 16 distinct comparisons; when the sample has too
few safe pairs for that, every distinct comparison is offered (fewer than 16).

The choice is a pure function of the prediction and a seed (the lease id), so the page, the API
and a retried request all see the same comparisons in the same on-screen order.

The store may import nothing of ours (not ``policy``), so ``FlingChoices.of`` is the one place
in the store that reads a logged prediction (``policy.types.Prediction.to_dict()``), and it
reads only the three fields these rules need.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any, Literal

import numpy as np

from store.enums import AnnotationAction, ComparisonLabel
from store.errors import InvalidInput
from store.payloads import POINT_NAMES, AnnotationPayload, Comparison, Pair

COMPARISONS = 16
TOP_FRACTION = 0.2
# two grasp points closer than this cannot be flung by two arms; policy.config's
# UFONetConfig.min_pair_distance defaults to it, so the model's unsafe mask and the questions agree
UNSAFE_PAIR_DISTANCE_M = 0.15
DUPLICATE_DISTANCE_M = 0.02
# an action point farther than this from every cloud point is not on the garment
MAX_POINT_OFF_CLOUD_M = 0.05
# a place target may instead lie on the bare table, the world frame's plane z = 0, within this
# height of it and no farther than MAX_TARGET_REACH_M from the garment's cloud. A click on the
# table gives z = 0; a rig's own place target is where its grippers open, 2 cm up (the
# simulator's PLACE_HEIGHT, which the scripted expert's answers carry): at 1 cm the API refused
# about one in five of the simulated annotator's answers in a learning-curve run (109, all folds)
TABLE_HEIGHT_TOLERANCE_M = 0.03
MAX_TARGET_REACH_M = 0.6
# point_problems' first pass: every COARSE_STRIDE-th cloud point (a 20 k cloud: 1,250). Squared
# in float32, a little inside the limit, so what it accepts the whole cloud accepts too
COARSE_STRIDE = 16
_NEAR_SQUARED = (MAX_POINT_OFF_CLOUD_M * (1 - 1e-5)) ** 2
# a comparison's xyz must be its candidates' xyz up to float rounding
CANDIDATE_TOLERANCE_M = 1e-4

CandidatePair = tuple[int, int]


@dataclass(frozen=True)
class FlingChoices:
    """What the rules need of a prediction: (K, 3) world-frame fling candidates, (K, K) R_CA
    with missing entries (the diagonal) as -inf, and the (K, K) unsafe mask."""

    candidates: np.ndarray
    r_ca: np.ndarray
    unsafe: np.ndarray

    @classmethod
    def of(cls, prediction: Mapping[str, Any] | None) -> FlingChoices | None:
        """The choices of a logged prediction; None when it has no fling candidates (a
        demonstration, or a sample logged without a model)."""
        if not prediction or not prediction.get("candidates_xyz"):
            return None
        candidates = np.asarray(prediction["candidates_xyz"], dtype=np.float64).reshape(-1, 3)
        if len(candidates) < 2:
            raise InvalidInput("this prediction has fewer than two fling candidates")
        k = len(candidates)
        raw = prediction.get("r_ca")
        if raw is None:
            raise InvalidInput("this prediction has no R_CA scores")
        scores = np.array([[-math.inf if value is None else float(value) for value in row] for row in raw])
        if scores.shape != (k, k):
            raise InvalidInput(f"R_CA has shape {scores.shape}, expected ({k}, {k})")
        unsafe = prediction.get("unsafe")
        mask = np.zeros((k, k), bool) if unsafe is None else np.asarray(unsafe, dtype=bool)
        if mask.shape != (k, k):
            raise InvalidInput(f"the unsafe mask has shape {mask.shape}, expected ({k}, {k})")
        return cls(candidates, np.nan_to_num(scores, nan=-math.inf), mask)

    def pair(self, pair: CandidatePair) -> Pair:
        left, right = pair
        return Pair(xyz=(tuple(self.candidates[left]), tuple(self.candidates[right])), candidates=pair)


def _required(prediction: Mapping[str, Any] | None) -> FlingChoices:
    return _present(FlingChoices.of(prediction))


def _present(choices: FlingChoices | None) -> FlingChoices:
    if choices is None:
        raise InvalidInput("this sample's prediction has no fling candidates")
    return choices


@dataclass(frozen=True)
class OfferedComparison:
    """A question for the annotator: ``first`` and ``second`` as stored, and which of them the
    page shows first (as pair "A")."""

    first: CandidatePair
    second: CandidatePair
    shown_first: Literal["first", "second"]

    def to_dict(self, choices: FlingChoices) -> dict[str, Any]:
        return {
            "first": choices.pair(self.first).model_dump(mode="json"),
            "second": choices.pair(self.second).model_dump(mode="json"),
            "shown_first": self.shown_first,
        }


def _duplicates(candidates: np.ndarray) -> set[int]:
    """Candidates within DUPLICATE_DISTANCE_M of a lower-indexed one."""
    distance = np.linalg.norm(candidates[:, None] - candidates[None], axis=-1)  # (K, K)
    return {k for k in range(len(candidates)) if (distance[k, :k] < DUPLICATE_DISTANCE_M).any()}


def ranked_pairs(prediction: Mapping[str, Any] | None) -> list[CandidatePair]:
    """Every pair the robot could fling, best R_CA first, each as its better orientation."""
    return _ranked(_required(prediction))


def _ranked(choices: FlingChoices) -> list[CandidatePair]:
    candidates, scores, unsafe = choices.candidates, choices.r_ca, choices.unsafe
    skipped = _duplicates(candidates)
    pairs: list[tuple[float, CandidatePair]] = []
    for j, k in combinations(range(len(candidates)), 2):
        if j in skipped or k in skipped or unsafe[j, k] or unsafe[k, j]:
            continue
        if np.linalg.norm(candidates[j] - candidates[k]) < UNSAFE_PAIR_DISTANCE_M:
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


def choose_comparisons(prediction: Mapping[str, Any] | None, seed: int | str) -> list[OfferedComparison]:
    """Up to 16 distinct comparisons between top-ranked pairs, in a random order, each shown
    first/second at random; the same seed always gives the same list."""
    return _choose(_required(prediction), seed)


def _choose(choices: FlingChoices, seed: int | str) -> list[OfferedComparison]:
    ranked = _ranked(choices)
    pool = ranked[: _pool_size(len(ranked))]
    rng = random.Random(f"foldloop-comparisons:{seed}")
    questions = list(combinations(pool, 2))
    rng.shuffle(questions)
    return [
        OfferedComparison(first, second, rng.choice(("first", "second")))
        for first, second in questions[:COMPARISONS]
    ]


def questions_for(prediction: Mapping[str, Any] | None, seed: int | str) -> list[dict[str, Any]]:
    """The comparisons of a sample as the page and the API send them; none without candidates."""
    choices = FlingChoices.of(prediction)
    if choices is None:
        return []
    return [question.to_dict(choices) for question in _choose(choices, seed)]


def why_no_comparisons(prediction: Mapping[str, Any] | None) -> str | None:
    """Why a sample offers no comparison, in words for the annotator; None when it offers some.
    An untrained model puts all its candidates within centimetres, so every pair is unsafe."""
    choices = FlingChoices.of(prediction)
    if choices is None:
        return "the model predicted no fling candidates for this sample"
    ranked = _ranked(choices)
    if len(ranked) >= 2:
        return None
    k = len(choices.candidates)
    total = k * (k - 1) // 2
    flingable = "none" if not ranked else "only one"
    return (f"{flingable} of the {total} pairs of the model's {k} candidates can be flung (the others have their "
            f"points closer than {UNSAFE_PAIR_DISTANCE_M:.2f} m or repeat a candidate), and a comparison needs two")


def _model_pair(choices: FlingChoices, own: Sequence[Sequence[float]]) -> CandidatePair | None:
    """The two candidates the annotator's (left, right) pair is, in either order, if it is."""
    ends = [np.flatnonzero(np.linalg.norm(choices.candidates - np.asarray(point), axis=1) <= CANDIDATE_TOLERANCE_M)
            for point in own]
    if len(ends) != 2 or not len(ends[0]) or not len(ends[1]) or ends[0][0] == ends[1][0]:
        return None
    return int(ends[0][0]), int(ends[1][0])


def why_best_vs_all_unasked(prediction: Mapping[str, Any] | None, own: Sequence[Sequence[float]]) -> str | None:
    """Why "is your pair better than every predicted pair?" is not asked for this fling pair
    (it is recorded as not asked, ``best_vs_all`` null); None when it is asked."""
    choices = FlingChoices.of(prediction)
    if choices is None or not _ranked(choices):
        return "the model has no pair the robot could fling to compare yours with"
    pair = _model_pair(choices, own)
    if pair is not None:
        return f"your pair is the model's own pair (candidates {pair[0]} and {pair[1]})"
    return None


def best_vs_all(prediction: Mapping[str, Any] | None, own: Sequence[Sequence[float]], answer: bool) -> list[Comparison]:
    """The comparisons a best-vs-all answer stands for. "Yes, my pair beats every predicted
    pair" is one comparison per flingable predicted pair with the annotator's pair (world
    frame, left then right) first and better; "no" says nothing about any single pair, so it
    yields nothing (recording it as "second better" was a bug in the authors' tool)."""
    if len(own) != 2:
        raise InvalidInput(f"a fling pair has 2 points, got {len(own)}")
    return _wins(_required(prediction), own) if answer else []


def _wins(choices: FlingChoices, own: Sequence[Sequence[float]]) -> list[Comparison]:
    mine = Pair(xyz=(tuple(own[0]), tuple(own[1])))
    return [
        Comparison(first=mine, second=choices.pair(pair), label=ComparisonLabel.first_better, source="best_vs_all")
        for pair in _ranked(choices)
    ]


def check_candidate_indices(answer: AnnotationPayload, count: int) -> None:
    """Refuse an answer whose comparisons name a fling candidate beyond the sample's ``count``."""
    highest = answer.max_candidate_index()
    if highest >= count:
        raise InvalidInput(f"a comparison names candidate {highest} but this sample has {count}")


def table_targets(action: AnnotationAction) -> tuple[int, ...]:
    """Which of an answer's points are place targets: those may lie on the bare table, where
    a garment is put down, while grasps and picks must be on the cloth."""
    return tuple(i for i, name in enumerate(POINT_NAMES[action]) if name.endswith("place"))


def point_problems(points: Sequence[Sequence[float]], cloud: np.ndarray,
                   targets: Sequence[int] = ()) -> list[str | None]:
    """Per action point, why the store refuses it on this (N, 3) cloud, or None where it is
    accepted: the one rule behind submitting, offering the model's points and checking a click.
    A point is on the garment (within MAX_POINT_OFF_CLOUD_M of the cloud); one whose index is
    in ``targets`` may be on the table plane instead.

    Most points asked about lie on the cloth (the model's grasps snap to observed points, a
    click lands on the cloud), and a point that near one of every COARSE_STRIDE-th cloud points
    is near the cloud: those are settled by that share of the work, and only the others are
    measured against every point. The answers are those of measuring every point against the
    whole cloud; /api/sample asks them for its 18 suggested points on every request."""
    coarse = cloud[::COARSE_STRIDE]
    problems: list[str | None] = []
    for i, point in enumerate(points):
        here = np.asarray(point, dtype=np.float32)
        offsets = coarse - here
        if len(coarse) and float(np.einsum("ij,ij->i", offsets, offsets).min()) <= _NEAR_SQUARED:
            problems.append(None)
            continue
        distance = float(np.min(np.linalg.norm(cloud - here, axis=1)))
        if distance <= MAX_POINT_OFF_CLOUD_M:
            problems.append(None)
        elif i not in targets:
            problems.append(f"{distance:.2f} m from the garment's cloud (at most {MAX_POINT_OFF_CLOUD_M} m)")
        elif abs(point[2]) <= TABLE_HEIGHT_TOLERANCE_M and distance <= MAX_TARGET_REACH_M:
            problems.append(None)
        else:
            problems.append(f"{distance:.2f} m from the garment's cloud at height {point[2]:.2f} m: a place target "
                            f"lies on the cloth or on the table (z = 0) within {MAX_TARGET_REACH_M} m of it")
    return problems


def _check_on_cloud(answer: AnnotationPayload, cloud: np.ndarray | None) -> None:
    """Every action point lies on the garment: within MAX_POINT_OFF_CLOUD_M of a cloud point."""
    if not answer.action_points:
        return
    if cloud is None:
        raise InvalidInput("this sample has no point cloud, so it takes no action points")
    targets = table_targets(answer.action)
    problems = point_problems(answer.action_points, cloud, targets)
    for name, point, problem in zip(POINT_NAMES[answer.action], answer.action_points, problems):
        if problem is not None:  # named as the page names it: the first point the store refuses
            raise InvalidInput(f"{name} is {problem}, at {[round(float(c), 3) for c in point]}")


def _check_comparisons(answer: AnnotationPayload, choices: FlingChoices | None) -> None:
    """Ranking comparisons belong to fling answers and name the model's candidates, with those
    candidates' coordinates; best-vs-all comparisons are the store's to derive."""
    if any(comparison.source == "best_vs_all" for comparison in answer.comparisons):
        raise InvalidInput("send best_vs_all as true/false; the server derives its comparisons")
    if not answer.comparisons:
        return
    if answer.action is not AnnotationAction.fling:
        raise InvalidInput("pair comparisons belong to fling answers only")
    pairs = [pair for comparison in answer.comparisons for pair in (comparison.first, comparison.second)]
    if any(pair.candidates is None for pair in pairs):
        raise InvalidInput("a ranking comparison names its pairs' candidate indices")
    check_candidate_indices(answer, 0 if choices is None else len(choices.candidates))
    assert choices is not None  # a comparison names a candidate, so there are some
    for pair in pairs:
        if not np.allclose(pair.xyz, choices.candidates[list(pair.candidates)], atol=CANDIDATE_TOLERANCE_M):
            raise InvalidInput(f"the coordinates of pair {list(pair.candidates)} are not those candidates'")


def checked_answer(
    answer: AnnotationPayload, prediction: Mapping[str, Any] | None, cloud: np.ndarray | None
) -> AnnotationPayload:
    """The answer as the store keeps it, once every rule of this module holds for the sample
    (its logged ``prediction`` and (N, 3) world-frame ``cloud``): the best-vs-all reply
    expanded into comparisons. InvalidInput says which rule failed."""
    _check_on_cloud(answer, cloud)
    choices = FlingChoices.of(prediction)
    _check_comparisons(answer, choices)
    if not answer.best_vs_all:
        return answer
    extra = _wins(_present(choices), answer.action_points)
    return answer.model_copy(update={"comparisons": [*answer.comparisons, *extra]})
