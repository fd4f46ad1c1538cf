"""One episode: observe -> decide -> (drag into reach) -> execute -> record, until done or failed.

The garment state machine is the paper's: unfolding (fling, drag or pick-and-place) until the
decider moves to fold1 (UFONet's smoothed score passed its threshold, or the expert saw the
garment smooth) or ``max_unfold_steps`` unfolding steps were spent; then fold1, then fold2,
then done. A fold counts as done when the rig's ground truth says it took, or, on a rig without
ground truth, once it ran; a fold that did not take is tried ``fold_tries`` times, then left.
The episode fails at ``max_steps`` executed actions or when the garment leaves the workspace.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np

from policy.ufonet import UNFOLDING_ACTIONS as UNFOLDING  # the unfolding head's choices
from robot_worker.decide import Decider, Decision, OutOfWorkspace, Stage, drag_into_reach
from robot_worker.rig import Frame, GroundTruth, Outcome, Rig, RigStopped, execute
from store.enums import ActionType, EpisodeStatus
from store.errors import InvalidInput

log = logging.getLogger(__name__)

_NEXT = {Stage.fold1: Stage.fold2, Stage.fold2: Stage.done}


@dataclass(frozen=True)
class EpisodeConfig:
    """Args:
        max_steps: executed actions before the episode fails (the paper's 10).
        max_unfold_steps: unfolding actions before folding starts whatever the state.
        fold_tries: attempts at a fold that did not take before moving on.
        min_points: fewer seen garment points than this means the garment left the view.
    """

    max_steps: int = 10
    max_unfold_steps: int = 8
    fold_tries: int = 2
    min_points: int = 100

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.max_unfold_steps < 1 or self.fold_tries < 1 or self.min_points < 1:
            raise ValueError(f"episode limits must be >= 1, got {self}")


@runtime_checkable
class HasClothState(Protocol):
    """A rig that knows its cloth's vertex positions (the simulator): they are logged as
    "sim_state" so the simulated annotator can restore the cloth and roll actions out."""

    @property
    def positions(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Step:
    """One step as it is logged: ``outcome`` None for the final "done" step (nothing runs)."""

    index: int
    frame: Frame
    decision: Decision
    outcome: Outcome | None
    before: GroundTruth | None
    after: GroundTruth | None
    sim_state: np.ndarray | None


@dataclass(frozen=True)
class EpisodeResult:
    status: EpisodeStatus
    success: bool | None
    final_coverage: float | None
    final_iou: float | None
    steps: int  # executed actions
    reason: str
    rig_stopped: bool = False  # the rig raised RigStopped (a replay ran out, an emergency stop)


@dataclass
class GarmentState:
    """Where the state machine is; ``after_step`` moves it on."""

    config: EpisodeConfig
    stage: str = Stage.unfolding
    executed: int = 0
    unfold_steps: int = 0
    fold_tries: int = 0

    def after_step(self, action: ActionType, outcome: Outcome | None, after: GroundTruth | None) -> None:
        self.executed += 1
        if self.stage == Stage.unfolding and action is ActionType.fold1:
            self.stage = Stage.fold1  # the decider judged the garment smooth
        if self.stage == Stage.unfolding:
            self.unfold_steps += action in UNFOLDING
            if self.unfold_steps >= self.config.max_unfold_steps:
                self.stage = Stage.fold1
        elif action.value == self.stage and outcome is not None and outcome.ok:
            self.fold_tries += 1
            took = after is None or bool(getattr(after, self.stage))
            if took or self.fold_tries >= self.config.fold_tries:
                self.stage, self.fold_tries = _NEXT[self.stage], 0


def run_episode(rig: Rig, decider: Decider, config: EpisodeConfig, rng: np.random.Generator,
                record: Callable[[Step], None], stop: Callable[[], str | None]) -> EpisodeResult:
    """Run from the rig's current (reset) state. ``record`` logs each step before the next
    begins; ``stop`` is asked before each step and returns why to stop (abort, shutdown) or None."""
    state = GarmentState(config)
    try:
        return _steps(rig, decider, config, rng, record, stop, state)
    except RigStopped as error:
        return replace(_result(EpisodeStatus.failed, False, None, state.executed, f"the rig stopped: {error}"),
                       rig_stopped=True)


def _steps(rig: Rig, decider: Decider, config: EpisodeConfig, rng: np.random.Generator,
           record: Callable[[Step], None], stop: Callable[[], str | None], state: GarmentState) -> EpisodeResult:
    after = rig.metrics()
    while state.stage == Stage.done or state.executed < config.max_steps:
        reason = stop()
        if reason is not None:
            return _result(EpisodeStatus.aborted, False, after, state.executed, reason)
        frame, before = rig.observe(), after  # nothing has moved the garment since it was measured
        if len(frame.points_xyz) < config.min_points:
            return _result(EpisodeStatus.failed, False, before, state.executed, "the garment left the camera's view")
        cloth = np.array(rig.positions, dtype=np.float32) if isinstance(rig, HasClothState) else None
        try:
            decision = decider.decide(frame, state.stage, rng)
        except InvalidInput as error:  # e.g. too few points for UFONet: a view nothing can act on
            return _result(EpisodeStatus.failed, False, before, state.executed, f"no decision possible: {error}")
        if state.stage == Stage.done:  # logged so the classifier learns "done" too; nothing runs
            record(Step(state.executed, frame, decision, None, before, before, cloth))
            success = before is None or bool(before.fold1 and before.fold2)
            return _result(EpisodeStatus.succeeded if success else EpisodeStatus.failed, success, before,
                           state.executed, "folded" if success else "both folds ran but the garment is not folded")
        try:
            drag = drag_into_reach(rig, frame, decision.action)
        except OutOfWorkspace as error:
            return _result(EpisodeStatus.failed, False, before, state.executed, str(error))
        if drag is not None:
            decision = replace(decision, action=drag, fallback="drag")
        outcome = execute(rig, decision.action)
        after = rig.metrics()
        if outcome is not None and not outcome.ok:
            log.info("step %d: %s did not run: %s", state.executed, decision.action.action_type.value, outcome.reason)
        record(Step(state.executed, frame, decision, outcome, before, after, cloth))
        state.after_step(decision.action.action_type, outcome, after)
    return _result(EpisodeStatus.failed, False, after, state.executed, f"not folded within {config.max_steps} steps")


def _result(status: EpisodeStatus, success: bool, metrics: GroundTruth | None, steps: int, reason: str) -> EpisodeResult:
    if metrics is None:  # a rig without ground truth: success is "both folds ran"; no coverage
        return EpisodeResult(status, success, None, None, steps, reason)
    return EpisodeResult(status, success, float(metrics.coverage), float(metrics.iou), steps, reason)
