"""The validated shape of what clients send: an annotation. One schema serves the web forms,
the JSON API, the simulated annotator and the MCAP import, so every path refuses the same
bad input with the same message."""

from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from store.enums import AnnotationAction, ComparisonLabel
from store.errors import InvalidInput

_GRASPS = ("left grasp", "right grasp")
_PICK_AND_PLACE = ("left pick", "right pick", "left place", "right place")
# the world-frame points each answer carries, in this order: a fling grasps with the left and the
# right arm; a drag, pick-and-place and the folds pick with both arms and place with both (a drag
# needs its places as much as a fold: the rig must know where to pull the garment to, and the
# policy's drag head predicts them)
POINT_NAMES: dict[AnnotationAction, tuple[str, ...]] = {
    AnnotationAction.fling: _GRASPS,
    AnnotationAction.drag: _PICK_AND_PLACE,
    AnnotationAction.pick_and_place: _PICK_AND_PLACE,
    AnnotationAction.fold1: _PICK_AND_PLACE,
    AnnotationAction.fold2: _PICK_AND_PLACE,
    AnnotationAction.done: (),
    AnnotationAction.invalid: (),
}
POINT_COUNTS: dict[AnnotationAction, int] = {action: len(names) for action, names in POINT_NAMES.items()}

Point = tuple[float, float, float]


def _finite(point: Point) -> Point:
    if not all(math.isfinite(value) for value in point):
        raise ValueError(f"point {list(point)} has a non-finite coordinate")
    return point


class Pair(BaseModel):
    """Two grasp points (left, right). ``candidates`` names them as indices into the model's K
    fling candidates; it is None for the annotator's own pair in a best-vs-all comparison."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    xyz: tuple[Point, Point]
    candidates: Optional[tuple[int, int]] = None

    @field_validator("xyz")
    @classmethod
    def _finite_points(cls, value: tuple[Point, Point]) -> tuple[Point, Point]:
        return (_finite(value[0]), _finite(value[1]))

    @field_validator("candidates")
    @classmethod
    def _distinct(cls, value: Optional[tuple[int, int]]) -> Optional[tuple[int, int]]:
        if value is not None and (value[0] == value[1] or min(value) < 0):
            raise ValueError(f"candidate pair {list(value)} must name two different candidates")
        return value


class Comparison(BaseModel):
    """One judgement between two pairs. ``label`` speaks of ``first`` and ``second`` as
    stored; ``shown_first`` records which of them the annotator saw first on screen."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    first: Pair
    second: Pair
    label: ComparisonLabel
    shown_first: Literal["first", "second"] = "first"
    source: Literal["ranking", "best_vs_all"] = "ranking"


class AnnotationPayload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    action: AnnotationAction
    action_points: list[Point] = Field(default_factory=list)
    invalid_reason: Optional[str] = Field(default=None, max_length=2000)
    comparisons: list[Comparison] = Field(default_factory=list, max_length=256)
    best_vs_all: Optional[bool] = None
    seconds_spent: Optional[float] = Field(default=None, ge=0, allow_inf_nan=False)

    @field_validator("action_points")
    @classmethod
    def _finite_points(cls, value: list[Point]) -> list[Point]:
        return [_finite(point) for point in value]

    @model_validator(mode="after")
    def _consistent(self) -> AnnotationPayload:
        expected = POINT_COUNTS[self.action]
        if len(self.action_points) != expected:
            raise ValueError(
                f"{self.action.value} needs {expected} action points, got {len(self.action_points)}"
            )
        if self.action is AnnotationAction.invalid and not (self.invalid_reason or "").strip():
            raise ValueError("an invalid sample needs a reason")
        if self.best_vs_all is not None and self.action is not AnnotationAction.fling:
            raise ValueError("best_vs_all is only asked for fling answers")
        return self

    def max_candidate_index(self) -> int:
        """The largest candidate index any comparison names (-1 when none does)."""
        indices = [
            index
            for comparison in self.comparisons
            for pair in (comparison.first, comparison.second)
            for index in (pair.candidates or ())
        ]
        return max(indices, default=-1)


def parse_annotation(data: object) -> AnnotationPayload:
    """Validate a client's annotation, turning pydantic's report into one readable message."""
    if isinstance(data, AnnotationPayload):
        return data
    try:
        return AnnotationPayload.model_validate(data)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in issue['loc']) or 'payload'}: {issue['msg']}"
            for issue in error.errors()
        )
        raise InvalidInput(f"invalid annotation: {problems}") from None
