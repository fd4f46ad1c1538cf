"""Who chooses each step's action: UFONet from a checkpoint, or the simulator's scripted expert.

Both answer ``decide(frame, stage, rng) -> Decision`` for the garment state machine of
``robot_worker.episode``; the exploration, the drag fallback and the uncertainty score live
here as plain functions so they are tested on their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from policy.policy import Policy
from policy.types import Observation, Prediction
from policy.ufonet import UNFOLDING_ACTIONS
from robot_worker.rig import Action, Frame, Rig
from store.enums import ActionType

EXPLORATION_TOP_SHARE = 0.2  # exploration picks among the top 20 % of safe pairs by R_CA (paper)
DRAG_PLACE_HEIGHT = 0.02  # a drag lets go this high above the table
DRAG_MARGIN = 0.1  # a fallback drag pulls the garment this much farther than the shortfall (m)
MAX_DRAG = 0.5  # and never farther than this in one drag (m)
MIN_GRASP_GAP = 0.1  # the two grasps of a fallback drag are at least this far apart (m)
REACH_SAMPLE = 1500  # cloth points tested for reach when looking for a drag grasp


class Stage:
    """The garment state machine's stages (the paper's appendix): unfolding until smoothed,
    then fold1, then fold2, then done."""

    unfolding = "unfolding"
    fold1 = "fold1"
    fold2 = "fold2"
    done = "done"


@dataclass(frozen=True)
class Decision:
    """What to execute and why: ``prediction`` is None for the expert; ``exploratory`` when a
    random top pair replaced the best; ``fallback`` "drag" when a drag replaced points out of
    reach; ``uncertainty`` is the queue's sort key (see ``uncertainty``)."""

    action: Action
    prediction: Prediction | None = None
    exploratory: bool = False
    fallback: str | None = None
    uncertainty: float = 0.0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


class Decider(Protocol):
    """``decide`` returns the stage's action; in ``Stage.done`` a ``done`` action (nothing runs,
    the step is logged with what the decider saw)."""

    checkpoint_version: int | None

    def decide(self, frame: Frame, stage: str, rng: np.random.Generator) -> Decision: ...


DONE = Action(ActionType.done, np.zeros((0, 3)))


# ---- exploration and uncertainty -----------------------------------------------------------

def safe_pairs_by_score(prediction: Prediction) -> list[tuple[int, int]]:
    """Safe candidate pairs (i < j) from the highest R_CA down."""
    k = len(prediction.candidates_xyz)
    pairs = [(i, j) for i in range(k) for j in range(i + 1, k) if not prediction.unsafe[i, j]]
    return sorted(pairs, key=lambda pair: -float(prediction.r_ca[pair]))


def choose_fling_pair(prediction: Prediction, exploration_rate: float,
                      rng: np.random.Generator) -> tuple[tuple[int, int], bool]:
    """The pair to fling and whether it was exploratory: with probability ``exploration_rate``
    a uniformly random pair among the top ``EXPLORATION_TOP_SHARE`` of safe pairs by R_CA
    (at least one), else the prediction's best pair."""
    ranked = safe_pairs_by_score(prediction)
    if not ranked or rng.random() >= exploration_rate:
        return prediction.best_pair, False
    top = max(1, math.ceil(EXPLORATION_TOP_SHARE * len(ranked)))
    return ranked[int(rng.integers(top))], True


def uncertainty(prediction: Prediction, action_type: ActionType) -> float:
    """The ``uncertain`` queue's key, in [0, 1], higher = less sure.

    For a fling it is exp(-margin), the margin being the R_CA gap between the two best safe
    pairs: that is the choice an annotator's ranking corrects, and a small gap means the model
    could as well have flung another pair. For other actions, the normalised entropy of the
    action-type probabilities: there the question is which action, not which pair."""
    if action_type is ActionType.fling:
        ranked = safe_pairs_by_score(prediction)
        if len(ranked) < 2:
            return 1.0
        margin = float(prediction.r_ca[ranked[0]] - prediction.r_ca[ranked[1]])
        return float(math.exp(-max(margin, 0.0)))
    probs = np.array([p for p in prediction.action_probabilities.values() if p > 0])
    if len(probs) < 2:
        return 0.0
    return float(-(probs * np.log(probs)).sum() / math.log(len(prediction.action_probabilities)))


# ---- reach -----------------------------------------------------------------------------------

def drag_into_reach(rig: Rig, frame: Frame, action: Action) -> Action | None:
    """A drag that pulls the garment towards the arms when a point of ``action`` is out of
    reach, or None when every point is reachable. Raises ``OutOfWorkspace`` when no seen cloth
    is within reach at all (the garment has left the workspace).

    Generic for any rig (it only asks ``rig.reachable``): grasp the reachable cloth nearest to
    the unreachable points (two grasps ``MIN_GRASP_GAP`` apart) and pull them along the
    direction from those points towards the reachable part of the garment, by the shortfall
    plus ``DRAG_MARGIN`` (at most ``MAX_DRAG``), shortened until the places are reachable."""
    far = np.array([p for p in action.points if not rig.reachable(p)])
    if len(far) == 0:
        return None
    cloud = np.asarray(frame.points_xyz, dtype=np.float64)
    cloud = cloud[:: max(1, len(cloud) // REACH_SAMPLE)]
    near = cloud[[rig.reachable(p) for p in cloud]] if len(cloud) else cloud
    if len(near) < 2:
        raise OutOfWorkspace("no seen cloth is within the arms' reach")
    target = far.mean(axis=0)
    order = np.argsort(np.linalg.norm(near[:, :2] - target[:2], axis=1))
    first = near[order[0]]
    apart = [i for i in order[1:] if np.linalg.norm(near[i, :2] - first[:2]) >= MIN_GRASP_GAP]
    second = near[apart[0]] if apart else near[order[-1]]
    direction = near.mean(axis=0)[:2] - target[:2]
    direction /= max(float(np.linalg.norm(direction)), 1e-9)
    distance = min(float(np.linalg.norm(first[:2] - target[:2])) + DRAG_MARGIN, MAX_DRAG)
    grasps = sorted([first, second], key=lambda p: p[0])  # left arm (smaller x) first
    for _ in range(4):
        places = [np.array([*(g[:2] + direction * distance), DRAG_PLACE_HEIGHT]) for g in grasps]
        if all(rig.reachable(q) for q in places):
            return Action(ActionType.drag, np.array([*grasps, *places]))
        distance /= 2
    raise OutOfWorkspace("no drag brings the garment back into reach")


class OutOfWorkspace(Exception):
    """The garment is out of the arms' reach and no drag brings it back: the episode fails."""


# ---- the two deciders ----------------------------------------------------------------------

class ModelDecider:
    """UFONet's choice. Unfolding: the unfolding head's action (fling: the best R_CA pair, or
    with ``exploration_rate`` a top pair; drag / pick-and-place: their predicted points) until
    the smoothed score passes the threshold; then fold1's, then fold2's predicted points.
    ``Policy.predict`` already puts every grasp on an observed point."""

    def __init__(self, policy: Policy, checkpoint_version: int | None, exploration_rate: float) -> None:
        self.policy = policy
        self.checkpoint_version = checkpoint_version
        self.exploration_rate = exploration_rate

    def decide(self, frame: Frame, stage: str, rng: np.random.Generator) -> Decision:
        prediction = self.policy.predict(Observation(frame.points_xyz, frame.points_rgb),
                                         seed=int(rng.integers(2**31)))
        action_type = ActionType(prediction.action_type)
        if stage == Stage.done:
            return Decision(DONE, prediction, uncertainty=uncertainty(prediction, ActionType.done),
                            arrays=prediction.arrays())
        if stage == Stage.unfolding and prediction.is_smoothed:
            action_type = ActionType.fold1
        elif stage != Stage.unfolding:
            action_type = ActionType(stage)
        elif action_type not in UNFOLDING_ACTIONS:
            action_type = ActionType.fling  # the unfolding head chose among these; be explicit
        exploratory = False
        if action_type is ActionType.fling:
            pair, exploratory = choose_fling_pair(prediction, self.exploration_rate, rng)
            points = np.array(sorted(prediction.candidates_xyz[list(pair)], key=lambda p: p[0]))  # left first
        else:
            points = np.vstack(prediction.pick_place(action_type))
        return Decision(Action(action_type, points), prediction, exploratory,
                        uncertainty=uncertainty(prediction, action_type), arrays=prediction.arrays())


class ExpertDecider:
    """The simulator's scripted expert (ground truth), whose samples are the demonstrations.
    In a fold stage it folds whatever its own rule would do, as ``run_expert_episode`` does."""

    checkpoint_version = None

    def __init__(self, rig: Rig) -> None:
        self.rig = rig

    def decide(self, frame: Frame, stage: str, rng: np.random.Generator) -> Decision:
        from robot_worker.sim import expert

        if stage == Stage.done:
            return Decision(DONE)
        if stage == Stage.unfolding:
            chosen = expert.expert_action(self.rig, frame, 0)
        else:
            chosen = expert.fold_action(self.rig, frame, ActionType(stage))
        fallback = "drag" if chosen.action_type is ActionType.drag else None  # the expert drags only into reach
        return Decision(Action(chosen.action_type, chosen.points), fallback=fallback)
