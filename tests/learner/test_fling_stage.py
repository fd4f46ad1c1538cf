"""Stage 1b, the self-supervised fling stage: the scorer learns a ranking from flings it is
told the outcome of, on held-out states too, and the rollouts it has are never flung again."""

from __future__ import annotations

import json

import numpy as np
import pytest
from factories import camera, tshirt_cloud

from learner import fling_stage
from learner.datasets import SplitRule
from learner.fling_stage import FlingStageConfig, fling_states
from learner.scorer import ScorerConfig
from policy.ufonet import UFONet
from store.enums import ActionType, RoundPolicy, Split
from store.models import Garment
from store.samples import SampleFields, log_sample
from tests.learner.store_data import CATEGORY, CONFIG, shirt_nocs, start_episodes


@pytest.fixture
def db(any_db):
    """This module's store on both databases: the learner reads it with queries of its own."""
    return any_db

PAIRS = 6


def _logged_states(db, blobs, episodes: int, steps: int) -> None:
    """Unfolding steps of simulated expert episodes, as a worker logs them (cloud, camera, the
    cloth's state); the cloth is not simulated here, so its state is a placeholder."""
    rng = np.random.default_rng(0)
    with db.transaction() as session:
        garment = Garment(name="ls-sim", category=CATEGORY, split=Split.train, width_m=0.7, length_m=0.75,
                          template_params={"made": "by hand"})
        session.add(garment)
    for episode in start_episodes(db, [garment], episodes, RoundPolicy.expert):
        for step in range(steps):
            xyz, rgb = tshirt_cloud(rng, 3000)
            log_sample(db, blobs, episode.id, step, {"xyz": xyz, "rgb": rgb, "nocs": shirt_nocs(xyz),
                                                     "sim_state": np.zeros((10, 3), np.float32)},
                       SampleFields(camera=camera(), action_type=ActionType.fling, action_points=xyz[:2].tolist()))


def _known_rollouts(db, blobs, path) -> None:
    """The rollouts file a stopped pretrain leaves, with rewards by a known rule: the wider the
    grasp across the table, the more the fling canonicalises and aligns."""
    rng = np.random.default_rng(1)
    with path.open("w") as out:
        for state in fling_states(db, CATEGORY, SplitRule()):
            cloud = blobs.get_array(state.cloud)
            pairs = cloud[rng.choice(len(cloud), (PAIRS, 2))]
            width = np.abs(pairs[:, 0, 0] - pairs[:, 1, 0])
            rewards = [[float(4 * w - 1), float(2 * w)] for w in width]
            out.write(json.dumps({"sample_id": state.sample_id, "part": state.part, "oracle": "quick",
                                  "pairs": pairs.tolist(), "rewards": rewards}) + "\n")


@pytest.mark.slow
def test_the_scorer_learns_to_rank_held_out_states_pairs_from_their_rollouts(db, blobs, tmp_path, monkeypatch):
    _logged_states(db, blobs, episodes=10, steps=4)
    path = tmp_path / "fling.jsonl"
    _known_rollouts(db, blobs, path)
    monkeypatch.setattr(fling_stage, "_fling_all", lambda job: pytest.fail("a kept rollout was flung again"))
    config = FlingStageConfig(states=40, pairs=PAIRS, scorer=ScorerConfig(steps=400))
    summary = fling_stage.fling_stage(db, blobs, UFONet(CONFIG), CATEGORY, SplitRule(), config, path)
    assert summary["states"] == 40 and summary["held_out_states"] == 8 and summary["flings"] == 40 * PAIRS
    assert summary["held_out_comparisons"] >= 50
    assert summary["ranking_accuracy_after"] >= 0.8
    assert summary["ranking_accuracy_after"] >= summary["ranking_accuracy_before"] + 0.2
