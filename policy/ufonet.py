"""UFONet (UniFolding, CoRL 2023): backbone -> point self-attention -> dense/global features -> heads.

``UFONet.forward(batch, targets=None)`` is the one path for training and inference. It returns a dict
of tensors; when ``targets`` name point pairs to score (simulator rewards, human comparisons), their
R_C / R_A / R_CA come back too. The loss equations live in ``learner/losses.py`` (policy/ may not
import learner/), which turns these outputs and the targets into scalars.

Frames: ``xyz`` is the world frame in metres (z up, table at z = 0); NOCS is DESIGN.md §6's
canonical frame in [0, 1]^3.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn

from policy import keys
from policy.backbone import SparseResUNet
from policy.config import UFONetConfig
from policy.types import POINT_ACTIONS
from store.enums import ActionType

# Classification heads: the unfolding stage picks among these, the folding stage among those.
UNFOLDING_ACTIONS: tuple[ActionType, ...] = (ActionType.fling, ActionType.drag,
                                             ActionType.pick_and_place)
FOLDING_ACTIONS: tuple[ActionType, ...] = (ActionType.drag, ActionType.fold1, ActionType.fold2,
                                           ActionType.done)
# keys.ACTION_POINTS axes: (POINT_ACTIONS, pick/place, left/right arm, xyz), one attention + offset head
ACTION_POINTS_SHAPE = (len(POINT_ACTIONS), 2, 2, 3)
_POINT_COUNT = len(POINT_ACTIONS) * 2 * 2


def mlp(widths: list[int], *, last_activation: bool = False) -> nn.Sequential:
    """Linear layers ``widths[0] -> ... -> widths[-1]`` with ReLU between (and after, if asked)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(widths)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2 or last_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def interpolation_weights(queries: torch.Tensor, points: torch.Tensor, alpha: float) -> torch.Tensor:
    """exp(-alpha * |q - p|), normalised over points: (B, Q, 3), (B, N, 3) -> (B, Q, N).

    A softmax of -alpha * distance, which is the same normalised weight without underflow."""
    return torch.softmax(-alpha * torch.cdist(queries, points), dim=-1)


class AttentionLayer(nn.Module):
    """Pre-norm self-attention + feed-forward; keys/values optionally a strided subset of points."""

    def __init__(self, config: UFONetConfig) -> None:
        super().__init__()
        d = config.feature_dim
        self.heads = config.attention_heads
        self.keys = config.attention_keys
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.ff = mlp([d, 2 * d, d])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape  # (B, N, d)
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if self.keys is not None and self.keys < n:
            stride = n // self.keys
            k, v = k[:, :, ::stride][:, :, : self.keys], v[:, :, ::stride][:, :, : self.keys]
        att = F.scaled_dot_product_attention(q, k, v)  # (B, h, N, d/h)
        x = x + self.proj(att.transpose(1, 2).reshape(b, n, d))
        return x + self.ff(self.norm2(x))


class PointTransformer(nn.Module):
    """Backbone features + learned xyz positional embedding -> attention layers -> MLP to F_d."""

    def __init__(self, config: UFONetConfig) -> None:
        super().__init__()
        d = config.feature_dim
        self.pos = mlp([3, d, d])
        self.layers = nn.ModuleList(AttentionLayer(config) for _ in range(config.attention_layers))
        self.out = mlp([d, *config.dense_channels], last_activation=True)

    def forward(self, feats: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        centred = xyz - xyz.mean(dim=1, keepdim=True)  # (B, N, 3): translation-invariant embedding
        x = feats + self.pos(centred)
        for layer in self.layers:
            x = layer(x)
        return self.out(x)  # (B, N, F_d)


class PairScorer(nn.Module):
    """R_C, R_A, the alignment weight beta and R_CA = (1 - beta) R_C + beta R_A of an unordered point
    pair, from features and NOCS interpolated at its two ends and their xyz."""

    def __init__(self, config: UFONetConfig) -> None:
        super().__init__()
        width = 2 * (config.dense_channels[-1] + 6)
        self.embed = mlp([width, *config.pair_channels], last_activation=True)
        e = config.pair_channels[-1]
        self.r_c = mlp([e, e, 1])
        self.r_a = mlp([e, e, 1])
        self.alignment_mlp = mlp([e, e, 1]) if config.learn_alignment_weight else None
        self.alignment_weight = config.alignment_weight
        self.alpha = config.feature_alpha

    def forward(self, dense: torch.Tensor, nocs: torch.Tensor, xyz: torch.Tensor,
                pairs: torch.Tensor) -> dict[str, torch.Tensor]:
        """dense (B, N, F), nocs (B, N, 3), xyz (B, N, 3), pairs (B, P, 2, 3) world frame -> (B, P)."""
        return self.score(self.inputs(dense, nocs, xyz, pairs))

    def inputs(self, dense: torch.Tensor, nocs: torch.Tensor, xyz: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """What the scorer's own weights see of each pair end: the features and NOCS interpolated
        there and its xyz, (B, P, 2, F + 6). Nothing here is learnt by the scorer, so the learner
        can compute it once and train the scorer alone on it (``learner.scorer``)."""
        b, p = pairs.shape[:2]
        ends = pairs.reshape(b, 2 * p, 3)  # (B, 2P, 3)
        w = interpolation_weights(ends, xyz, self.alpha)  # (B, 2P, N)
        return torch.cat([w @ dense, ends, w @ nocs], dim=-1).view(b, p, 2, -1)

    def score(self, point: torch.Tensor) -> dict[str, torch.Tensor]:
        """``inputs``' (B, P, 2, F + 6) -> R_C, R_A, beta and R_CA, each (B, P)."""
        b, p = point.shape[:2]
        # both orders, averaged: a pair scores the same whichever arm is listed first
        e = self.embed(torch.cat([point.flatten(2), point.flip(2).flatten(2)], dim=0))  # (2B, P, E)
        r_c = self.r_c(e).squeeze(-1).view(2, b, p).mean(0)
        r_a = self.r_a(e).squeeze(-1).view(2, b, p).mean(0)
        if self.alignment_mlp is None:
            beta = torch.full_like(r_c, self.alignment_weight)
        else:
            beta = torch.sigmoid(self.alignment_mlp(e).squeeze(-1).view(2, b, p).mean(0))
        return {keys.R_C: r_c, keys.R_A: r_a, keys.ALIGNMENT_WEIGHT: beta,
                keys.R_CA: (1 - beta) * r_c + beta * r_a}


class UFONet(nn.Module):
    def __init__(self, config: UFONetConfig) -> None:
        super().__init__()
        self.config = config
        c, h, k = config, config.head_hidden, config.num_candidates
        fd, fg = config.dense_channels[-1], config.global_channels[-1]
        self.backbone = SparseResUNet(c)
        self.transformer = PointTransformer(c)
        self.global_mlp = mlp([fd, *c.global_channels])
        self.unfold_cls = mlp([fg, h, len(UNFOLDING_ACTIONS)])
        self.fold_cls = mlp([fg, h, len(FOLDING_ACTIONS)])
        self.smoothed_cls = mlp([fg, h, 1])
        self.nocs_head = mlp([fd, h, 3])
        # fling voting on [F_d, predicted NOCS]: K attention logits, K offsets (NOCS), K score logits
        self.fling_head = mlp([fd + 3, h, 5 * k])
        # POINT_ACTIONS x pick/place x left/right: 16 points by attention + offset in task space
        self.points_head = mlp([fd, h, 4 * _POINT_COUNT])
        self.pair_scorer = PairScorer(c)

    def forward(self, batch: dict[str, torch.Tensor],
                targets: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Run UFONet on ``batch[keys.XYZ]`` (B, N, 3), world frame. Every key is named in ``policy.keys``.

        Returns tensors: ``DENSE`` (B, N, F_d), ``GLOBAL`` (B, F_g), ``UNFOLD_LOGITS`` (B, 3),
        ``FOLD_LOGITS`` (B, 4), ``SMOOTHED_LOGIT`` (B,), ``NOCS`` (B, N, 3), ``CANDIDATES_NOCS`` /
        ``CANDIDATES_XYZ`` (B, K, 3), ``CANDIDATE_LOGITS`` (B, K), ``ACTION_POINTS`` (B, 4, 2, 2, 3)
        (``POINT_ACTIONS`` x pick/place x left/right x xyz) and the candidate pair matrices ``R_C``,
        ``R_A``, ``R_CA``, ``ALIGNMENT_WEIGHT`` (B, K, K) (diagonal not masked here). With
        ``targets``: ``SIM_R_C`` / ``SIM_R_A`` (B, P) for ``targets[SIM_PAIRS]`` and ``PREF_R_CA1`` /
        ``PREF_R_CA2`` (B, P) for ``targets[PREF_PAIRS1 / PREF_PAIRS2]`` (each (B, P, 2, 3)); the
        preference pairs see detached features unless ``config.preference_reaches_backbone``.
        """
        xyz = batch[keys.XYZ]
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"batch['xyz'] must be (B, N, 3) world-frame points, got {tuple(xyz.shape)}")
        b = xyz.shape[0]
        k = self.config.num_candidates
        dense = self.transformer(self.backbone(xyz), xyz)  # (B, N, F_d)
        glob = self.global_mlp(dense).amax(dim=1)  # (B, F_g); amax: ~40x faster than max(), no indices
        nocs = self.nocs_head(dense)  # (B, N, 3)
        out = {
            keys.DENSE: dense, keys.GLOBAL: glob, keys.NOCS: nocs,
            keys.UNFOLD_LOGITS: self.unfold_cls(glob), keys.FOLD_LOGITS: self.fold_cls(glob),
            keys.SMOOTHED_LOGIT: self.smoothed_cls(glob).squeeze(-1),
        }
        out.update(self._fling(dense, nocs, xyz))
        out[keys.ACTION_POINTS] = self._action_points(dense, xyz)
        cand = out[keys.CANDIDATES_XYZ]  # (B, K, 3)
        grid = torch.stack([cand[:, :, None].expand(b, k, k, 3), cand[:, None].expand(b, k, k, 3)], dim=3)
        scores = self.pair_scorer(dense, nocs, xyz, grid.reshape(b, k * k, 2, 3))
        out.update({name: v.view(b, k, k) for name, v in scores.items()})
        if targets:
            out.update(self._target_pairs(dense, nocs, xyz, targets))
        return out

    def _fling(self, dense: torch.Tensor, nocs: torch.Tensor, xyz: torch.Tensor) -> dict[str, torch.Tensor]:
        """K candidates by attention-weighted offset voting in NOCS space, mapped to task space."""
        b, n, _ = dense.shape
        k = self.config.num_candidates
        c = nocs.detach()  # voting does not train the NOCS head (as the authors)
        raw = self.fling_head(torch.cat([dense, c], dim=-1))  # (B, N, 5K)
        att = torch.softmax(raw[..., :k], dim=1)  # (B, N, K), sums to 1 over points
        offsets = raw[..., k : 4 * k].view(b, n, k, 3)  # (B, N, K, 3)
        cand_nocs = (att[..., None] * (c[:, :, None] + offsets)).sum(dim=1)  # (B, K, 3)
        w = interpolation_weights(cand_nocs, c, self.config.nocs_alpha)  # (B, K, N)
        return {keys.CANDIDATES_NOCS: cand_nocs, keys.CANDIDATES_XYZ: w @ xyz,
                keys.CANDIDATE_LOGITS: raw[..., 4 * k :].mean(dim=1)}  # logits (B, K)

    def _action_points(self, dense: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """Pick and place points of every POINT_ACTIONS action by attention + offset regression in
        task space (the fling voting's form, one softmax over the points per predicted point)."""
        b, n, _ = dense.shape
        raw = self.points_head(dense)  # (B, N, 4 * P)
        att = torch.softmax(raw[..., :_POINT_COUNT], dim=1)  # (B, N, P)
        offsets = raw[..., _POINT_COUNT:].view(b, n, _POINT_COUNT, 3)
        pts = (att[..., None] * (xyz[:, :, None] + offsets)).sum(dim=1)  # (B, P, 3)
        return pts.view(b, *ACTION_POINTS_SHAPE)

    def _target_pairs(self, dense: torch.Tensor, nocs: torch.Tensor, xyz: torch.Tensor,
                      targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        if keys.SIM_PAIRS in targets:
            s = self.pair_scorer(dense, nocs.detach(), xyz, _check_pairs(targets[keys.SIM_PAIRS], xyz))
            out[keys.SIM_R_C], out[keys.SIM_R_A] = s[keys.R_C], s[keys.R_A]
        if keys.PREF_PAIRS1 in targets:
            if not self.config.preference_reaches_backbone:
                dense = dense.detach()
            nocs = nocs.detach()
            for pairs_key, out_key in ((keys.PREF_PAIRS1, keys.PREF_R_CA1), (keys.PREF_PAIRS2, keys.PREF_R_CA2)):
                out[out_key] = self.pair_scorer(dense, nocs, xyz, _check_pairs(targets[pairs_key], xyz))[keys.R_CA]
        return out


def _check_pairs(pairs: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    if pairs.ndim != 4 or pairs.shape[0] != xyz.shape[0] or pairs.shape[2:] != (2, 3):
        raise ValueError(f"point pairs must be (B={xyz.shape[0]}, P, 2, 3) world frame, got {tuple(pairs.shape)}")
    return pairs
