"""``Policy.predict(observation) -> Prediction``: all the worker sees of UFONet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from policy import keys
from policy.checkpoint import load_checkpoint
from policy.config import UFONetConfig
from policy.preprocess import sample_points
from policy.types import Observation, Prediction, best_safe_pair, pick_place_fields
from policy.ufonet import FOLDING_ACTIONS, UNFOLDING_ACTIONS, UFONet


class Policy:
    """Wraps a UFONet for inference: preprocessing, one batched forward pass, numpy results with
    every grasp (fling candidates, pick points) on an observed point of the cloth."""

    def __init__(self, model: UFONet) -> None:
        self.model = model.eval()
        self.config: UFONetConfig = model.config

    @classmethod
    def from_checkpoint(cls, source: str | Path | bytes, config: UFONetConfig | None = None) -> Policy:
        return cls(load_checkpoint(source, config).model)

    def predict(self, observation: Observation | list[Observation],
                seed: int | None = None) -> Prediction | list[Prediction]:
        """Predict for one observation, or for a list in one batch (returns a list then).

        ``seed`` fixes the point sampling (tests, replay); ``None`` draws one. Observation i of a
        batch is sampled with ``seed + i``, recorded as its ``Prediction.sample_seed``.
        """
        single = isinstance(observation, Observation)
        batch = [observation] if single else list(observation)
        if not batch or not all(isinstance(o, Observation) for o in batch):
            raise TypeError("predict takes an Observation or a non-empty list of Observations")
        base = int(np.random.default_rng().integers(2**31)) if seed is None else int(seed)
        seeds = [base + i for i in range(len(batch))]
        index = [sample_points(o.xyz, self.config, rng=s) for o, s in zip(batch, seeds)]
        xyz = np.stack([o.xyz[i] for o, i in zip(batch, index)])  # (B, N, 3)
        with torch.inference_mode():
            out = self.model({keys.XYZ: torch.from_numpy(xyz)})
        preds = [self._prediction({k: v[b].numpy() for k, v in out.items()}, xyz[b], seeds[b], index[b])
                 for b in range(len(batch))]
        return preds[0] if single else preds

    def _prediction(self, out: dict[str, np.ndarray], xyz: np.ndarray, seed: int,
                    index: np.ndarray) -> Prediction:
        """One observation's outputs (and its N input points ``xyz``) -> Prediction, grasps snapped."""
        cfg = self.config
        smoothed = float(1.0 / (1.0 + np.exp(-out[keys.SMOOTHED_LOGIT])))
        is_smoothed = smoothed > cfg.smoothed_threshold
        actions, logits = ((FOLDING_ACTIONS, out[keys.FOLD_LOGITS]) if is_smoothed
                           else (UNFOLDING_ACTIONS, out[keys.UNFOLD_LOGITS]))
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        # Grasps go on the cloth. Training keeps the soft exp(-alpha d) mapping, which can land between
        # two regions of an ambiguous NOCS prediction; here, as the authors' inference, a candidate
        # is the input point whose predicted NOCS is nearest its NOCS, and a pick point the nearest
        # input point. Place points stay where predicted (they are not on the cloth by nature).
        cand = xyz[_nearest(out[keys.CANDIDATES_NOCS], out[keys.NOCS])]  # (K, 3)
        points = out[keys.ACTION_POINTS].copy()  # (POINT_ACTIONS, pick/place, arm, xyz)
        points[:, 0] = xyz[_nearest(points[:, 0].reshape(-1, 3), xyz)].reshape(points[:, 0].shape)
        dist = np.linalg.norm(cand[:, None] - cand[None], axis=-1)  # (K, K)
        unsafe = dist < cfg.min_pair_distance
        np.fill_diagonal(unsafe, True)
        masked = {name: _mask_diagonal(out[name]) for name in (keys.R_C, keys.R_A, keys.R_CA)}
        best = best_safe_pair(masked[keys.R_CA], unsafe, dist)
        return Prediction(
            action_type=actions[int(np.argmax(probs))].value,
            action_probabilities={a.value: float(p) for a, p in zip(actions, probs)},
            smoothed_score=smoothed, is_smoothed=bool(is_smoothed),
            candidates_xyz=cand, candidates_nocs=out[keys.CANDIDATES_NOCS],
            unsafe=unsafe, best_pair=best, best_pair_xyz=cand[list(best)],
            **pick_place_fields(points),
            alignment_weight=_mask_diagonal(out[keys.ALIGNMENT_WEIGHT]) if cfg.learn_alignment_weight else None,
            sample_seed=seed, point_nocs=out[keys.NOCS], point_index=index,
            **masked,
        )


def _nearest(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(Q, 3), (N, 3) -> (Q,) index of the nearest point to each query (Euclidean).

    Summed coordinate by coordinate: numpy's reduction over a last axis of 3 took ~3 ms here."""
    squared = sum((queries[:, None, c] - points[None, :, c]) ** 2 for c in range(points.shape[1]))  # (Q, N)
    return np.argmin(squared, axis=1)


def _mask_diagonal(m: np.ndarray) -> np.ndarray:
    """(K, K) -> exactly symmetric float32 with a NaN diagonal (the scorer is symmetric up to rounding)."""
    out = ((m + m.T) / 2).astype(np.float32)
    np.fill_diagonal(out, np.nan)
    return out
