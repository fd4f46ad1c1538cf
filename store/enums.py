"""The closed vocabularies every process shares. Stored as their string values."""

from __future__ import annotations

import enum


class Role(str, enum.Enum):
    annotator = "annotator"
    operator = "operator"
    admin = "admin"


class GarmentCategory(str, enum.Enum):
    long_sleeve = "long_sleeve"
    short_sleeve = "short_sleeve"


class Split(str, enum.Enum):
    train = "train"
    test = "test"


class ActionType(str, enum.Enum):
    """Primitives a robot executes. ``fling``, ``drag`` and ``pick_and_place`` unfold;
    ``drag``, ``fold1``, ``fold2`` and ``done`` belong to folding."""

    fling = "fling"
    drag = "drag"
    pick_and_place = "pick_and_place"
    fold1 = "fold1"
    fold2 = "fold2"
    done = "done"


# What an annotator may answer for a sample: any action type, or that the sample is unusable.
AnnotationAction = enum.Enum(  # type: ignore[misc]
    "AnnotationAction",
    {**{action.name: action.value for action in ActionType}, "invalid": "invalid"},
    type=str,
    module=__name__,
)


class ComparisonLabel(str, enum.Enum):
    first_better = "first_better"
    second_better = "second_better"
    equal = "equal"
    cant_tell = "cant_tell"


class Backend(str, enum.Enum):
    sim = "sim"
    replay = "replay"
    real = "real"


class RoundStatus(str, enum.Enum):
    pending = "pending"
    running = "running"
    paused = "paused"
    done = "done"
    aborted = "aborted"


class EpisodeStatus(str, enum.Enum):
    pending = "pending"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    aborted = "aborted"


class CheckpointStatus(str, enum.Enum):
    candidate = "candidate"
    published = "published"
    rejected = "rejected"
    retired = "retired"


class LeaseStatus(str, enum.Enum):
    live = "live"
    submitted = "submitted"
    released = "released"
