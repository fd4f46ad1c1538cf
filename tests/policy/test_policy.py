import json

import numpy as np
import pytest

from policy.policy import Policy
from policy.types import Observation, Prediction
from store.enums import ActionType
from store.errors import InvalidInput


def test_predict_single_and_batch(tiny_model, cloud):
    policy = Policy(tiny_model)
    one = policy.predict(Observation(cloud), seed=0)
    many = policy.predict([Observation(cloud), Observation(cloud[::-1].copy())], seed=0)
    assert isinstance(one, Prediction) and len(many) == 2
    assert np.allclose(many[0].r_ca, one.r_ca, atol=1e-4, equal_nan=True)
    p = one
    assert ActionType(p.action_type)
    assert sum(p.action_probabilities.values()) == pytest.approx(1.0, abs=1e-5)
    assert p.action_type == max(p.action_probabilities, key=p.action_probabilities.get)
    stage = {"drag", "fold1", "fold2", "done"} if p.is_smoothed else {"fling", "drag", "pick_and_place"}
    assert set(p.action_probabilities) == stage
    assert p.is_smoothed == (p.smoothed_score > 0.1)
    assert p.candidates_xyz.shape == p.candidates_nocs.shape == (8, 3)
    for m in (p.r_c, p.r_a, p.r_ca):
        assert m.shape == (8, 8) and m.dtype == np.float32
        assert np.isnan(np.diag(m)).all() and not np.isnan(m[~np.eye(8, dtype=bool)]).any()
    dist = np.linalg.norm(p.candidates_xyz[:, None] - p.candidates_xyz[None], axis=-1)
    assert np.array_equal(p.unsafe[~np.eye(8, dtype=bool)], (dist < 0.15)[~np.eye(8, dtype=bool)])
    i, j = p.best_pair
    safe = [(a, b) for a in range(8) for b in range(a + 1, 8) if not p.unsafe[a, b]]
    if safe:
        assert (i, j) in safe and p.r_ca[i, j] == max(p.r_ca[a, b] for a, b in safe)
    assert np.array_equal(p.best_pair_xyz, p.candidates_xyz[[i, j]])
    assert p.fold1_pick.shape == p.fold2_place.shape == (2, 3)


def test_prediction_json_round_trip(tiny_model, cloud):
    p = Policy(tiny_model).predict(Observation(cloud), seed=0)
    text = json.dumps(p.to_dict(), allow_nan=False)  # NaN diagonal becomes null
    back = Prediction.from_dict(json.loads(text))
    assert back.best_pair == p.best_pair and back.action_type == p.action_type
    assert np.array_equal(back.r_ca, p.r_ca, equal_nan=True) and np.array_equal(back.unsafe, p.unsafe)


def test_bad_observations_are_refused(tiny_model, cloud):
    with pytest.raises(InvalidInput, match="\\(N, 3\\) float"):
        Observation(cloud[:, :2])
    with pytest.raises(InvalidInput, match="uint8"):
        Observation(cloud, rgb=np.zeros((len(cloud), 3), np.float32))
    with pytest.raises(InvalidInput, match="at least 500"):
        Policy(tiny_model).predict(Observation(cloud[:50]))
