import numpy as np
import torch

from learner.losses import COMPARISON_CODES, preference_loss, ufonet_losses
from policy import keys
from policy.config import TINY
from policy.preprocess import sample_points
from store.enums import ComparisonLabel


def batch_of(clouds):
    return {keys.XYZ: torch.from_numpy(np.stack([c[sample_points(c, TINY, rng=0)] for c in clouds]))}


def test_shapes_for_n_4000_and_k_8(tiny_model, cloud):
    with torch.no_grad():
        out = tiny_model(batch_of([cloud, cloud]))
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert set(out) == {keys.DENSE, keys.GLOBAL, keys.NOCS, keys.UNFOLD_LOGITS, keys.FOLD_LOGITS,
                        keys.SMOOTHED_LOGIT, keys.CANDIDATES_NOCS, keys.CANDIDATES_XYZ, keys.CANDIDATE_LOGITS,
                        keys.ACTION_POINTS, keys.R_C, keys.R_A, keys.R_CA, keys.ALIGNMENT_WEIGHT}
    assert shapes[keys.NOCS] == (2, 4000, 3) and shapes[keys.DENSE] == (2, 4000, TINY.dense_channels[-1])
    assert shapes[keys.CANDIDATES_XYZ] == shapes[keys.CANDIDATES_NOCS] == (2, 8, 3)
    assert shapes[keys.R_CA] == shapes[keys.R_C] == shapes[keys.R_A] == (2, 8, 8)
    assert shapes[keys.UNFOLD_LOGITS] == (2, 3) and shapes[keys.FOLD_LOGITS] == (2, 4)
    assert shapes[keys.ACTION_POINTS] == (2, 4, 2, 2, 3) and shapes[keys.SMOOTHED_LOGIT] == (2,)
    # pair scores do not depend on which arm is listed first; the alignment weight is the fixed 0.3
    assert torch.allclose(out[keys.R_CA], out[keys.R_CA].transpose(1, 2), atol=1e-5)
    assert torch.allclose(out[keys.ALIGNMENT_WEIGHT], torch.full((2, 8, 8), 0.3))
    # candidates in task space are convex combinations of cloud points
    lo, hi = out[keys.CANDIDATES_XYZ].amin((0, 1)), out[keys.CANDIDATES_XYZ].amax((0, 1))
    assert (lo >= batch_of([cloud])[keys.XYZ].amin((0, 1)) - 1e-5).all()
    assert (hi <= batch_of([cloud])[keys.XYZ].amax((0, 1)) + 1e-5).all()


def preference_grads(model, cloud, reaches_backbone):
    model.config = type(model.config)(**{**model.config.__dict__,
                                         "preference_reaches_backbone": reaches_backbone})
    model.zero_grad()
    pairs = torch.rand(1, 3, 2, 3) * 0.2
    targets = {keys.PREF_PAIRS1: pairs, keys.PREF_PAIRS2: pairs.flip(1),
               keys.PREF_LABELS: torch.tensor([[COMPARISON_CODES[ComparisonLabel.first_better]] * 3])}
    out = model(batch_of([cloud]), targets)
    preference_loss(out[keys.PREF_R_CA1], out[keys.PREF_R_CA2], targets[keys.PREF_LABELS]).backward()
    return {name: p.grad is not None and bool(p.grad.abs().sum() > 0) for name, p in model.named_parameters()}


def test_preference_gradient_reaches_backbone_only_when_switched_on(tiny_model, cloud):
    tiny_model.train()
    detached = preference_grads(tiny_model, cloud, False)
    through = preference_grads(tiny_model, cloud, True)
    # weights only: the last biases of R_C / R_A cancel in exp R1 / (exp R1 + exp R2)
    scorer = {n for n in detached if n.startswith("pair_scorer.") and n.endswith(".weight")}
    assert all(detached[n] for n in scorer) and all(through[n] for n in scorer)
    assert not any(v for n, v in detached.items() if n.startswith(("backbone.", "transformer.")))
    assert any(v for n, v in through.items() if n.startswith("backbone."))
    # heads the preference loss has nothing to do with never get a gradient
    assert not any(v for n, v in through.items() if n.startswith(("points_head.", "unfold_cls.", "nocs_head.")))


def test_nocs_loss_trains_nocs_head_and_backbone_not_fling_head(tiny_model, cloud):
    tiny_model.train()
    out = tiny_model(batch_of([cloud]))
    ufonet_losses(out, {keys.NOCS_TARGET: torch.rand(1, 4000, 3)})["total"].backward()
    grads = {n: p.grad is not None and bool(p.grad.abs().sum() > 0) for n, p in tiny_model.named_parameters()}
    assert all(grads[n] for n in grads if n.startswith("nocs_head."))
    assert any(grads[n] for n in grads if n.startswith("backbone."))
    assert not any(grads[n] for n in grads if n.startswith(("fling_head.", "pair_scorer.", "points_head.")))
