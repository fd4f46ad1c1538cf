"""The episode loop and its garment state machine against the mock rig and a scripted decider."""

from __future__ import annotations

import numpy as np
from mocks.mock_rig import MockRig

from robot_worker.decide import DONE, Decision, Stage
from robot_worker.episode import EpisodeConfig, run_episode
from robot_worker.rig import Action, RigStopped
from store.enums import ActionType, EpisodeStatus

FLING = [[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0]]
FOLD = [[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]


class Scripted:
    """Flings ``flings`` times, then asks to fold; in a fold stage it folds. Records the stages."""

    checkpoint_version = None

    def __init__(self, flings: int) -> None:
        self.flings, self.stages = flings, []

    def decide(self, frame, stage, rng) -> Decision:
        self.stages.append(stage)
        if stage == Stage.done:
            return Decision(DONE)
        if stage == Stage.unfolding and self.flings > 0:
            self.flings -= 1
            return Decision(Action(ActionType.fling, FLING))
        return Decision(Action(ActionType.fold1 if stage == Stage.unfolding else ActionType(stage), FOLD))


def _run(rig, decider, **config):
    steps = []
    result = run_episode(rig, decider, EpisodeConfig(**config), np.random.default_rng(0), steps.append, lambda: None)
    return result, steps


def test_unfold_fold1_fold2_done():
    rig, decider = MockRig(), Scripted(flings=2)
    result, steps = _run(rig, decider)
    assert [s.decision.action.action_type.value for s in steps] == ["fling", "fling", "fold1", "fold2", "done"]
    assert decider.stages == ["unfolding", "unfolding", "unfolding", "fold2", "done"]
    assert result.status is EpisodeStatus.succeeded and result.success and result.steps == 4
    assert [s.index for s in steps] == [0, 1, 2, 3, 4] and steps[-1].outcome is None
    assert steps[0].sim_state.shape == (len(rig.cloud), 3)


def test_a_fold_that_does_not_take_is_tried_again_then_left():
    rig = MockRig()
    rig.on_execute = lambda r, n: r.folds.__setitem__(0, False)  # no fold ever takes
    result, steps = _run(rig, Scripted(flings=0))
    kinds = [s.decision.action.action_type.value for s in steps]
    assert kinds == ["fold1", "fold1", "fold2", "fold2", "done"]  # each tried twice, then moved on
    assert result.status is EpisodeStatus.failed and not result.success


def test_unfolding_gives_way_to_folding_after_its_budget_and_the_step_limit_fails():
    rig = MockRig()
    rig.on_execute = lambda r, n: r.folds.__setitem__(0, False)  # no fold ever takes
    result, steps = _run(rig, Scripted(flings=99), max_steps=4, max_unfold_steps=2)
    assert [s.decision.action.action_type.value for s in steps] == ["fling", "fling", "fold1", "fold1"]
    assert result.status is EpisodeStatus.failed and result.reason == "not folded within 4 steps"


def test_an_out_of_reach_step_is_logged_as_a_drag_fallback():
    rig = MockRig(offset=(0.0, 0.3), reach_y=0.45)  # the far edge (y 0.45..0.6) is out of reach
    far = [[-0.2, 0.55, 0.0], [0.2, 0.55, 0.0]]

    class Far(Scripted):
        def decide(self, frame, stage, rng):
            return Decision(Action(ActionType.fling, far))

    _, steps = _run(rig, Far(0), max_steps=1)
    assert steps[0].decision.action.action_type is ActionType.drag and steps[0].decision.fallback == "drag"
    assert rig.calls[0][0] == "drag"


def test_a_rig_that_stops_fails_the_episode_with_its_reason():
    rig = MockRig()

    def stop(r, n):
        raise RigStopped("emergency stop pressed")

    rig.on_execute = stop
    result, steps = _run(rig, Scripted(flings=3))
    assert result.status is EpisodeStatus.failed and "emergency stop pressed" in result.reason and steps == []
