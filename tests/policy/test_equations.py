"""UFONet's equations (DESIGN.md §5) against direct computations on stubbed heads and hand-made inputs.

Each test names the deliberate breakage of the code it was seen to catch (issue 12, item 6)."""

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import nn

from policy import keys
from policy.config import TINY
from policy.policy import Policy
from policy.types import POINT_ACTIONS, Observation, best_safe_pair
from policy.ufonet import PairScorer, UFONet


class Stub(nn.Module):
    """A stand-in head: records each input and answers ``answer(input)``."""

    def __init__(self, answer: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.answer = answer
        self.seen: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.seen.append(x)
        return self.answer(x)


def per_pair(values: list[float]) -> Stub:
    """A score head answering ``values`` (P,) for every row, whatever the embedding (2B, P, E)."""
    return Stub(lambda e: torch.tensor(values).expand(*e.shape[:-1])[..., None])


def returns(value: np.ndarray) -> Stub:
    """A head answering ``value`` (as float32, batch of one) whatever its input."""
    return Stub(lambda x: torch.tensor(value[None], dtype=torch.float32))


def scorer_inputs(b: int = 1, n: int = 40, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    dense = torch.rand(b, n, TINY.dense_channels[-1], generator=g)
    nocs, xyz = torch.rand(b, n, 3, generator=g), torch.rand(b, n, 3, generator=g) * 0.5
    return dense, nocs, xyz


def test_a_pair_good_on_canonicalisation_beats_one_good_on_alignment():
    """R_CA = 0.7 R_C + 0.3 R_A. Caught: R_C / R_A heads swapped; the weight back at 0.7 on R_A."""
    scorer = PairScorer(TINY)
    scorer.r_c, scorer.r_a = per_pair([1.0, 0.0]), per_pair([0.0, 1.0])
    dense, nocs, xyz = scorer_inputs()
    pairs = xyz[:, :4].reshape(1, 2, 2, 3)  # two pairs of cloud points
    s = scorer(dense, nocs, xyz, pairs)
    assert torch.equal(s[keys.R_C], torch.tensor([[1.0, 0.0]]))
    assert torch.equal(s[keys.R_A], torch.tensor([[0.0, 1.0]]))
    assert torch.allclose(s[keys.R_CA], torch.tensor([[0.7, 0.3]]))
    assert s[keys.R_CA][0, 0] > s[keys.R_CA][0, 1]
    assert torch.equal(s[keys.ALIGNMENT_WEIGHT], torch.full((1, 2), TINY.alignment_weight))


def softmax_over_points(logits: np.ndarray) -> np.ndarray:
    """(N, J) -> (N, J), each column summing to 1 over the N points."""
    e = np.exp(logits - logits.max(axis=0))
    return e / e.sum(axis=0)


def test_fling_candidates_are_offset_votes_in_nocs_mapped_by_exp_minus_50_d():
    """p_nocs_j = sum_n w_nj (c_n + u_nj), w softmax over points; p_j = sum_n e^(-50 |p_nocs_j - c_n|) x_n / sum.
    Caught: the softmax over the K candidates; alpha 1; the candidates replaced by the cloud's mean."""
    k, n = TINY.num_candidates, 30
    rng = np.random.default_rng(1)
    nocs, xyz = rng.random((n, 3)), rng.random((n, 3)) * 0.5
    raw = rng.normal(0, 2, (n, 5 * k))
    model = UFONet(TINY)
    model.fling_head = returns(raw)
    dense = torch.zeros(1, n, TINY.dense_channels[-1])
    out = model._fling(dense, torch.tensor(nocs[None], dtype=torch.float32), torch.tensor(xyz[None], dtype=torch.float32))
    att, offsets = softmax_over_points(raw[:, :k]), raw[:, k:4 * k].reshape(n, k, 3)
    cand_nocs = np.stack([(att[:, j, None] * (nocs + offsets[:, j])).sum(0) for j in range(k)])  # (K, 3)
    weights = np.exp(-50.0 * np.linalg.norm(cand_nocs[:, None] - nocs[None], axis=-1))  # (K, N)
    cand_xyz = (weights / weights.sum(1, keepdims=True)) @ xyz
    assert np.allclose(out[keys.CANDIDATES_NOCS][0].numpy(), cand_nocs, atol=1e-5)
    assert np.allclose(out[keys.CANDIDATES_XYZ][0].numpy(), cand_xyz, atol=1e-5)
    assert np.allclose(out[keys.CANDIDATE_LOGITS][0].numpy(), raw[:, 4 * k:].mean(0), atol=1e-5)
    # the fling head reads [F_d, predicted NOCS]
    assert torch.equal(model.fling_head.seen[0][0, :, -3:], torch.tensor(nocs, dtype=torch.float32))


def test_action_points_are_attention_weighted_offsets_from_the_cloud():
    """q_i = sum_n w_ni (x_n + u_ni), w softmax over points, for POINT_ACTIONS x pick/place x arm.
    Caught: the softmax over the 16 points instead of the cloud; offsets not added."""
    n, count = 25, len(POINT_ACTIONS) * 4
    rng = np.random.default_rng(2)
    xyz = rng.random((n, 3)) * 0.5
    raw = rng.normal(0, 2, (n, 4 * count))
    model = UFONet(TINY)
    model.points_head = returns(raw)
    got = model._action_points(torch.zeros(1, n, TINY.dense_channels[-1]), torch.tensor(xyz[None], dtype=torch.float32))
    att, offsets = softmax_over_points(raw[:, :count]), raw[:, count:].reshape(n, count, 3)
    want = np.stack([(att[:, i, None] * (xyz + offsets[:, i])).sum(0) for i in range(count)])
    assert got.shape == (1, len(POINT_ACTIONS), 2, 2, 3)
    assert np.allclose(got[0].reshape(-1, 3).numpy(), want, atol=1e-5)


def test_pair_embedding_reads_features_and_nocs_interpolated_at_each_end_in_both_orders():
    """e_jk = MLP([F_j, p_j, c_j, F_k, p_k, c_k]), F and c weighted by e^(-50 |p - x_n|); scores
    averaged over both orders. Caught: feature alpha changed; one order only."""
    dense, nocs, xyz = scorer_inputs(n=12, seed=3)
    scorer = PairScorer(TINY)
    embed = scorer.embed
    scorer.embed = Stub(embed)
    pairs = torch.stack([xyz[:, 0] + 0.01, xyz[:, 5]], dim=1)[:, None]  # (1, 1, 2, 3): one pair
    s = scorer(dense, nocs, xyz, pairs)
    seen = scorer.embed.seen[0]  # (2B, P, 2 (F + 6))
    ends = []
    for p in pairs[0, 0].numpy():
        w = np.exp(-50.0 * np.linalg.norm(xyz[0].numpy() - p, axis=1))
        w /= w.sum()
        ends.append(np.concatenate([w @ dense[0].numpy(), p, w @ nocs[0].numpy()]))
    assert np.allclose(seen[0, 0].numpy(), np.concatenate(ends), atol=1e-5)
    assert np.allclose(seen[1, 0].numpy(), np.concatenate(ends[::-1]), atol=1e-5)
    both = [scorer.r_c(embed(seen[i]))[0, 0].item() for i in (0, 1)]
    assert s[keys.R_C][0, 0].item() == pytest.approx(sum(both) / 2, rel=1e-5)


def test_best_pair_is_the_safe_pair_of_highest_r_ca_else_the_widest():
    """Caught: the lowest R_CA chosen; unsafe pairs not excluded; no widest-pair fallback."""
    r_ca = np.array([[np.nan, 5.0, 1.0, 2.0],
                     [5.0, np.nan, 0.5, 3.0],
                     [1.0, 0.5, np.nan, -1.0],
                     [2.0, 3.0, -1.0, np.nan]], np.float32)
    unsafe = np.eye(4, dtype=bool)
    unsafe[0, 1] = unsafe[1, 0] = True  # the top-scoring pair is too close for two arms
    dist = np.array([[0, 0.1, 0.3, 0.2], [0.1, 0, 0.25, 0.4], [0.3, 0.25, 0, 0.35], [0.2, 0.4, 0.35, 0]])
    assert best_safe_pair(r_ca, unsafe, dist) == (1, 3)
    assert best_safe_pair(-r_ca, unsafe, dist) == (2, 3)  # now the pair (2, 3) scores highest
    assert best_safe_pair(r_ca, np.ones((4, 4), bool), dist) == (1, 3)  # all unsafe: the widest, 0.4 m


def test_diagonal_is_unsafe_even_with_no_minimum_distance(tiny_model, cloud):
    """Caught: the diagonal not marked unsafe (with min_pair_distance 0 nothing else marks it)."""
    model = UFONet(dataclasses.replace(TINY, min_pair_distance=0.0))
    model.load_state_dict(tiny_model.state_dict())
    p = Policy(model).predict(Observation(cloud), seed=0)
    assert np.array_equal(p.unsafe, np.eye(8, dtype=bool))
    i, j = p.best_pair
    off = ~np.eye(8, dtype=bool)
    assert p.r_ca[i, j] == p.r_ca[off].max()


def stub_outputs(smoothed_probability: float, k: int = 4) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Hand-made UFONet outputs for Policy._prediction: two patches of cloth 0.4 m apart whose
    predicted NOCS are the same (an ambiguous, e.g. mirrored, prediction), and candidates there."""
    xyz = np.array([[0, 0, 0.01], [0.01, 0, 0.01], [0.4, 0, 0.01], [0.41, 0, 0.01], [0.2, 0.3, 0.01]], np.float32)
    nocs = np.array([[0.1, 0.5, 1], [0.12, 0.5, 1], [0.1, 0.5, 1], [0.12, 0.5, 1], [0.5, 0.9, 1]], np.float32)
    cand_nocs = np.array([[0.1, 0.5, 1], [0.12, 0.5, 1], [0.5, 0.9, 1], [0.5, 0.85, 1]], np.float32)[:k]
    weights = np.exp(-50 * np.linalg.norm(cand_nocs[:, None] - nocs[None], axis=-1))
    scores = np.arange(k * k, dtype=np.float32).reshape(k, k)
    logit = float(np.log(smoothed_probability / (1 - smoothed_probability)))
    out = {
        keys.SMOOTHED_LOGIT: np.float32(logit), keys.UNFOLD_LOGITS: np.array([0.0, 2.0, 1.0], np.float32),
        keys.FOLD_LOGITS: np.array([0.0, 0.0, 3.0, 1.0], np.float32), keys.NOCS: nocs,
        keys.CANDIDATES_NOCS: cand_nocs, keys.CANDIDATES_XYZ: (weights / weights.sum(1, keepdims=True)) @ xyz,
        keys.ACTION_POINTS: np.full((len(POINT_ACTIONS), 2, 2, 3), [0.38, 0.01, 0.05], np.float32),
        keys.R_C: scores, keys.R_A: scores.T.copy(), keys.R_CA: scores + scores.T,
        keys.ALIGNMENT_WEIGHT: np.full((k, k), 0.3, np.float32),
    }
    return out, xyz


def test_prediction_stage_probabilities_and_grasps_on_the_cloth(tiny_model):
    """smoothed > 0.1 -> folding head; softmax of that head; candidates and picks on observed points."""
    policy = Policy(tiny_model)
    out, xyz = stub_outputs(0.12)
    p = policy._prediction(out, xyz, seed=0, index=np.arange(len(xyz)))
    assert p.is_smoothed and p.action_type == "fold2"
    e = np.exp([0.0, 0.0, 3.0, 1.0])
    assert p.action_probabilities == pytest.approx(dict(zip(["drag", "fold1", "fold2", "done"], e / e.sum())))
    out, xyz = stub_outputs(0.08)
    p = policy._prediction(out, xyz, seed=0, index=np.arange(len(xyz)))
    assert not p.is_smoothed and p.action_type == "drag"
    # the soft mapping put candidate 0 half way between the patches, on no cloth
    assert np.linalg.norm(out[keys.CANDIDATES_XYZ][0] - [0.2, 0, 0.01]) < 0.01
    assert (p.candidates_xyz[:, None] == xyz[None]).all(-1).any(1).all()
    assert np.array_equal(p.candidates_xyz[0], xyz[0]) and np.array_equal(p.candidates_xyz[2], xyz[4])
    assert np.array_equal(p.drag_pick, xyz[[2, 2]])  # picks snap to the nearest observed point
    assert np.allclose(p.drag_place, [[0.38, 0.01, 0.05]] * 2)  # places stay as predicted
    # scores: symmetric, NaN diagonal, best pair the safe one of highest R_CA
    assert np.isnan(np.diag(p.r_ca)).all() and np.array_equal(p.r_ca, p.r_ca.T, equal_nan=True)
    assert p.unsafe[0, 1] and p.unsafe[2, 3] and not p.unsafe[0, 2]  # distances after snapping
    assert p.best_pair == (1, 3)  # R_CA = 5 (i + j): the highest safe pair
