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


class SkipReason(str, enum.Enum):
    """Why an annotator gave a sample back unanswered (``store.skips``)."""

    cant_judge = "cant_judge"
    bad_cloud = "bad_cloud"
    robot_error = "robot_error"


class ComparisonLabel(str, enum.Enum):
    first_better = "first_better"
    second_better = "second_better"
    equal = "equal"
    cant_tell = "cant_tell"


class Backend(str, enum.Enum):
    sim = "sim"
    replay = "replay"
    rig = "rig"  # a lab's own robot, driven through `foldloop worker --backend rig --rig MODULE:FACTORY`


class RoundPolicy(str, enum.Enum):
    """Who chooses a round's actions: UFONet from a checkpoint (the latest published one or a
    pinned version), or the simulator's scripted expert, whose samples are the demonstrations.
    The expert reads the simulator's ground truth, so it runs only on the ``sim`` backend."""

    checkpoint = "checkpoint"
    expert = "expert"


class RoundStatus(str, enum.Enum):
    pending = "pending"
    running = "running"
    paused = "paused"
    done = "done"
    aborted = "aborted"


class InitRecipe(str, enum.Enum):
    """How an episode's initial garment state is made (the paper's two recipes): a random
    lift and drop of one point, or one corner of a flat garment picked and placed elsewhere."""

    random_lift = "random_lift"
    corner_pick_and_place = "corner_pick_and_place"


# the paper's mix of initial states, defined once: 70 % random lift, 30 % corner pick-and-place
INIT_RECIPE_WEIGHTS: dict[InitRecipe, float] = {InitRecipe.random_lift: 0.7, InitRecipe.corner_pick_and_place: 0.3}


def draw_init_recipe(uniform: float) -> InitRecipe:
    """The recipe a uniform draw in [0, 1) picks by ``INIT_RECIPE_WEIGHTS`` (one draw, the way
    ``random.choices`` spends it, so the store's and the simulator's streams stay as they were)."""
    if not 0.0 <= uniform < 1.0:
        raise ValueError(f"a uniform draw must lie in [0, 1), got {uniform}")
    total, threshold = sum(INIT_RECIPE_WEIGHTS.values()), 0.0
    for recipe, weight in INIT_RECIPE_WEIGHTS.items():
        threshold += weight / total
        if uniform < threshold:
            return recipe
    return recipe  # rounding left the last threshold a hair under 1


class EpisodeStatus(str, enum.Enum):
    pending = "pending"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    aborted = "aborted"
    # its worker went silent mid-episode: samples kept, a fresh pending copy runs instead
    abandoned = "abandoned"


class CheckpointStatus(str, enum.Enum):
    candidate = "candidate"
    published = "published"
    rejected = "rejected"
    retired = "retired"


class LeaseStatus(str, enum.Enum):
    live = "live"
    submitted = "submitted"
    released = "released"
