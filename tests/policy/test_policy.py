import dataclasses
import json

import numpy as np
import pytest
import torch

from policy import keys
from policy.config import TINY
from policy.policy import Policy
from policy.preprocess import sample_points
from policy.types import POINT_ACTIONS, Observation, Prediction
from policy.ufonet import UFONet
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
    i, j = p.best_pair  # which pair wins: test_equations, on inputs where it matters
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


def test_every_point_action_has_points_and_per_point_arrays_stay_out_of_the_dict(tiny_model, cloud):
    p = Policy(tiny_model).predict(Observation(cloud), seed=5)
    for action in POINT_ACTIONS:
        pick, place = p.pick_place(action)
        assert pick.shape == place.shape == (2, 3) and np.isfinite(pick).all() and np.isfinite(place).all()
    with pytest.raises(InvalidInput, match="fling has no pick and place points"):
        p.pick_place(ActionType.fling)
    # the per-point NOCS and the sampled indices are blobs, reproducible from the recorded seed
    arrays = p.arrays()
    assert set(arrays) == set(keys.PREDICTION_ARRAYS) == {"pred_nocs", "pred_index"}
    assert arrays[keys.PRED_NOCS].shape == (4000, 3) and arrays[keys.PRED_NOCS].dtype == np.float32
    assert arrays[keys.PRED_INDEX].dtype == np.int32
    assert p.sample_seed == 5
    assert np.array_equal(arrays[keys.PRED_INDEX], sample_points(cloud, TINY, rng=p.sample_seed))
    d = p.to_dict()
    assert not {"point_nocs", "point_index", *keys.PREDICTION_ARRAYS} & set(d)
    assert d["alignment_weight"] is None  # fixed beta: nothing per pair to log
    back = Prediction.from_dict(json.loads(json.dumps(d, allow_nan=False)), arrays)
    assert np.array_equal(back.drag_place, p.drag_place) and back.sample_seed == 5
    assert np.array_equal(back.point_nocs, p.point_nocs) and np.array_equal(back.point_index, p.point_index)
    # a batch samples observation i with seed + i
    second = Policy(tiny_model).predict([Observation(cloud), Observation(cloud)], seed=5)[1]
    assert second.sample_seed == 6 and np.array_equal(second.point_index, sample_points(cloud, TINY, rng=6))


def test_learned_alignment_weight_is_logged_per_pair(cloud):
    torch.manual_seed(0)
    p = Policy(UFONet(dataclasses.replace(TINY, learn_alignment_weight=True)).eval()).predict(Observation(cloud), seed=0)
    w = p.alignment_weight
    assert w.shape == (8, 8) and np.isnan(np.diag(w)).all()
    off = ~np.eye(8, dtype=bool)
    assert ((w[off] > 0) & (w[off] < 1)).all()
    assert np.allclose(p.r_ca[off], ((1 - w) * p.r_c + w * p.r_a)[off], atol=1e-5)


def test_from_dict_refuses_broken_pair_matrices_and_reads_old_dicts(tiny_model, cloud):
    d = json.loads(json.dumps(Policy(tiny_model).predict(Observation(cloud), seed=0).to_dict()))
    skewed = [row[:] for row in d["r_ca"]]
    skewed[0][1] += 1.0
    with pytest.raises(InvalidInput, match="r_ca must be symmetric"):
        Prediction.from_dict({**d, "r_ca": skewed})
    finite_diagonal = [row[:] for row in d["r_c"]]
    finite_diagonal[3][3] = 0.5
    with pytest.raises(InvalidInput, match="r_c must have a NaN \\(null\\) diagonal"):
        Prediction.from_dict({**d, "r_c": finite_diagonal})
    with pytest.raises(InvalidInput, match="unknown \\['colour'\\]"):
        Prediction.from_dict({**d, "colour": 1})
    # logged before the drag / pick-and-place heads and the seed: still readable, NaN points
    old = {k: v for k, v in d.items() if not k.startswith(("drag_", "pick_and_place_"))
           and k not in ("alignment_weight", "sample_seed")}
    back = Prediction.from_dict(old)
    assert np.isnan(back.drag_pick).all() and back.sample_seed is None
    assert np.array_equal(back.fold1_pick, np.array(d["fold1_pick"], np.float32))


def test_grasps_are_snapped_onto_observed_points(tiny_model, cloud):
    """Caught: the soft NOCS -> xyz mapping's candidates (and unsnapped pick points) returned as they are."""
    p = Policy(tiny_model).predict(Observation(cloud), seed=2)
    seen = cloud[p.point_index]  # (N, 3) the input points
    # a fling candidate is the input point whose predicted NOCS is nearest the candidate's NOCS
    nearest = [int(np.argmin(np.linalg.norm(p.point_nocs - c, axis=1))) for c in p.candidates_nocs]
    assert np.array_equal(p.candidates_xyz, seen[nearest])
    for action in POINT_ACTIONS:
        pick, _ = p.pick_place(action)
        assert all((seen == row).all(axis=1).any() for row in pick), action
