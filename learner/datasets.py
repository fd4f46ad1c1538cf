"""The learner's two datasets, built from the store: demonstrations and human feedback.

Rows are read once, in the process that builds the dataset, into small frozen records; the
arrays (point clouds, ground-truth NOCS) are read from the blob store lazily, in
``__getitem__``, so a ``DataLoader`` worker pool loads them in parallel. Nothing here imports the
web app: everything comes through ``store``.

Splits (``SplitRule``) are by garment and by time: a sample of a test garment, or of a held-out
episode (whole episodes, so the near-identical consecutive steps of one garment state never
straddle the split), is validation data for every checkpoint, so no checkpoint ever trains on
what any checkpoint is evaluated on. The rule is recorded in each checkpoint's training summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch
from sqlalchemy import select
from torch.utils.data import DataLoader, Dataset, Sampler

from learner.losses import ACTION_CODES, COMPARISON_CODES
from policy import keys
from policy.config import UFONetConfig
from policy.preprocess import sample_points
from policy.ufonet import POINT_ACTIONS
from robot_worker.sim.expert import SMOOTH_COVERAGE
from robot_worker.sim.metrics import REWARD_SCALE
from store.blobs import BlobStore
from store.db import Database
from store.enums import ActionType, AnnotationAction, Backend, ComparisonLabel, GarmentCategory, RoundPolicy, Split
from store.models import Annotation, CollectionRound, Episode, Garment, Sample
from store.standing import standing

Part = Literal["train", "validation"]

# sample arrays named by contract 3 of the team sheet (the worker logs them under these names)
CLOUD, CLOUD_NOCS = "xyz", "nocs"
CANT_TELL = COMPARISON_CODES[ComparisonLabel.cant_tell]


@dataclass(frozen=True)
class SplitRule:
    """Which samples are held out: those of test-split garments, and those of every
    ``holdout_every``-th episode (by id, so the assignment never changes as data arrives)."""

    holdout_every: int = 5

    def __post_init__(self) -> None:
        if self.holdout_every < 2:
            raise ValueError(f"holdout_every={self.holdout_every} must be >= 2 (1 would hold out everything)")

    def part(self, episode_id: int, garment_split: Split) -> Part:
        held_out = garment_split is Split.test or episode_id % self.holdout_every == self.holdout_every - 1
        return "validation" if held_out else "train"

    def to_dict(self) -> dict[str, Any]:
        return {"garments": "test split held out", "episodes": f"id % {self.holdout_every} == "
                f"{self.holdout_every - 1} held out", **asdict(self)}


@dataclass(frozen=True)
class StepRecord:
    """One logged step as a dataset item: where its arrays are, the action (the expert's or an
    annotator's) and its ``points`` (P, 3) world frame in the store's order (fling: left, right;
    the others: left pick, right pick, left place, right place), and its stage."""

    sample_id: int
    episode_id: int
    blobs: dict[str, str]
    action: ActionType
    points: tuple[tuple[float, float, float], ...]
    smoothed: bool


@dataclass(frozen=True)
class DemoRecord(StepRecord):
    """An expert step; ``rewards`` (R_C, R_A) of a fling, else None."""

    garment_id: int
    rewards: tuple[float, float] | None


@dataclass(frozen=True)
class FeedbackRecord(StepRecord):
    """One annotation (not superseded, not "invalid") of one sample, with its comparisons as
    (first pair (2, 3), second pair (2, 3), label code); ``cant_tell`` already left out."""

    annotation_id: int
    comparisons: tuple[tuple[tuple[tuple[float, ...], ...], tuple[tuple[float, ...], ...], int], ...]


def fling_rewards(before: dict[str, Any] | None, after: dict[str, Any] | None) -> tuple[float, float] | None:
    """(R_C, R_A) of an action from the sim metrics before and after it (ClothFunnels' rewards,
    as ``robot_worker.sim.metrics.rewards``): the drop in canonicalisation and alignment
    distance over 0.072. None when either side lacks them (a real rig)."""
    names = ("canonicalisation", "alignment")
    if not before or not after or any(before.get(n) is None or after.get(n) is None for n in names):
        return None
    return tuple((float(before[n]) - float(after[n])) / REWARD_SCALE for n in names)  # type: ignore[return-value]


def _smoothed(action: ActionType, coverage: float | None, predicted_smoothed: bool | None) -> bool:
    """Whether the garment lies smooth: the smoothed classifier's question, on whose answer the
    worker leaves the unfolding stage for fold1 (``robot_worker.decide``).

    Where the simulator's coverage before the step is known (every demonstration), it is the
    expert's own rule, coverage >= 0.8. The action is not the label: fold2 and done states are
    folded, as compact as a crumpled shirt, and a fold1 forced when the unfolding steps ran out
    starts from a crumpled one; labelling them smoothed (as the folding stage) taught a tiny
    model to score crumpled shirts 0.59, far above the threshold. Without coverage (an
    annotator's answer) a fold1 says smoothed, a drag keeps the prediction's own stage, and
    everything else (unfolding actions, a folded garment) is not smoothed."""
    if coverage is not None:
        return coverage >= SMOOTH_COVERAGE
    if action is ActionType.drag and predicted_smoothed is not None:
        return predicted_smoothed
    return action is ActionType.fold1


def _points(raw: Sequence[Sequence[float]] | None) -> tuple[tuple[float, float, float], ...]:
    return tuple((float(p[0]), float(p[1]), float(p[2])) for p in (raw or ()))


def demo_records(db: Database, category: GarmentCategory, rule: SplitRule) -> dict[Part, list[DemoRecord]]:
    """Every logged step of the simulator's expert rounds of ``category``, by split part."""
    query = (
        select(Sample, Episode.id, Garment.id, Garment.split)
        .join(Episode, Sample.episode_id == Episode.id)
        .join(CollectionRound, Episode.round_id == CollectionRound.id)
        .join(Garment, Episode.garment_id == Garment.id)
        .where(CollectionRound.policy == RoundPolicy.expert, CollectionRound.backend == Backend.sim,
               CollectionRound.category == category, Sample.action_type.is_not(None))
        .order_by(Sample.id)
    )
    parts: dict[Part, list[DemoRecord]] = {"train": [], "validation": []}
    with db.session() as session:
        for sample, episode_id, garment_id, split in session.execute(query):
            if CLOUD not in sample.blobs or CLOUD_NOCS not in sample.blobs:
                continue
            action = sample.action_type
            coverage = (sample.metrics_before or {}).get("coverage")
            parts[rule.part(episode_id, split)].append(DemoRecord(
                sample_id=sample.id, episode_id=episode_id, garment_id=garment_id,
                blobs={name: sample.blobs[name] for name in (CLOUD, CLOUD_NOCS)},
                action=action, points=_points(sample.action_points),
                smoothed=_smoothed(action, coverage, None),
                rewards=fling_rewards(sample.metrics_before, sample.metrics_after)
                if action is ActionType.fling else None,
            ))
    return parts


def feedback_records(db: Database, category: GarmentCategory, rule: SplitRule,
                     up_to_annotation: int | None = None) -> dict[Part, list[FeedbackRecord]]:
    """Every standing annotation of a ``category`` sample with id <= ``up_to_annotation``.

    An annotation some later row supersedes is never counted; several annotators' answers on one
    sample are all kept; "invalid" answers (an unusable sample) and ``cant_tell`` comparisons are
    left out. Comparisons are as stored: the best-vs-all answer already expanded (one "first
    better" comparison of the annotator's pair against each predicted pair)."""
    query = (
        select(Annotation, Sample, Episode.id, Garment.split)
        .join(Sample, Annotation.sample_id == Sample.id)
        .join(Episode, Sample.episode_id == Episode.id)
        .join(CollectionRound, Episode.round_id == CollectionRound.id)
        .join(Garment, Episode.garment_id == Garment.id)
        .where(CollectionRound.category == category, standing(),
               Annotation.action != AnnotationAction.invalid)
        .order_by(Annotation.id)
    )
    if up_to_annotation is not None:
        query = query.where(Annotation.id <= up_to_annotation)
    parts: dict[Part, list[FeedbackRecord]] = {"train": [], "validation": []}
    with db.session() as session:
        for annotation, sample, episode_id, split in session.execute(query):
            if CLOUD not in sample.blobs:
                continue
            action = ActionType(annotation.action.value)
            parts[rule.part(episode_id, split)].append(FeedbackRecord(
                annotation_id=annotation.id, sample_id=sample.id, episode_id=episode_id,
                blobs={CLOUD: sample.blobs[CLOUD]}, action=action, points=_points(annotation.action_points),
                smoothed=_smoothed(action, None, (sample.prediction or {}).get("is_smoothed")),
                comparisons=_comparisons(annotation.comparisons),
            ))
    return parts


def _comparisons(stored: list[dict[str, Any]]) -> tuple:
    out = []
    for c in stored:
        label = ComparisonLabel(c["label"])
        if label is ComparisonLabel.cant_tell:
            continue
        first = tuple(tuple(map(float, p)) for p in c["first"]["xyz"])
        second = tuple(tuple(map(float, p)) for p in c["second"]["xyz"])
        out.append((first, second, COMPARISON_CODES[label]))
    return tuple(out)


def _nearest(cloud: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index of the cloud point nearest to each of ``points`` (P, 3)."""
    return np.argmin(((cloud[None] - points[:, None]) ** 2).sum(-1), axis=1)


def _action_targets(action: ActionType, points: np.ndarray) -> dict[str, torch.Tensor]:
    """Targets every item carries (zeros where the action has none, so batches stack): the
    action code, the fling pair (2, 3) and the pick/place points (2, 2, 3) of POINT_ACTIONS."""
    fling = points if action is ActionType.fling and len(points) == 2 else np.zeros((2, 3), np.float32)
    has_points = action in POINT_ACTIONS and len(points) == 4
    pick_place = points.reshape(2, 2, 3) if has_points else np.zeros((2, 2, 3), np.float32)
    return {keys.ACTION: torch.tensor(ACTION_CODES[action]),
            keys.FLING_XYZ: torch.from_numpy(np.ascontiguousarray(fling, np.float32)),
            keys.POINTS_TARGET: torch.from_numpy(np.ascontiguousarray(pick_place, np.float32)),
            HAS_POINTS: torch.tensor(float(has_points))}


# per-item masks the losses need beside policy.keys' targets
HAS_POINTS = "has_points"  # (B,) 0/1: the action's pick/place points are known
HAS_REWARD = "has_reward"  # (B,) 0/1: the fling's R_C / R_A are known


class _StoreDataset(Dataset):
    """Records plus the blob store they point into; ``seed`` fixes each item's point sampling
    (validation), ``None`` samples afresh every time (training)."""

    def __init__(self, records: Sequence[Any], blobs: BlobStore, config: UFONetConfig,
                 seed: int | None = None) -> None:
        self.records = list(records)
        self.blobs = blobs
        self.config = config
        self.seed = seed

    def __len__(self) -> int:
        return len(self.records)

    def _cloud(self, record: StepRecord) -> tuple[np.ndarray, np.ndarray]:
        """The full cloud (M, 3) and the indices (N,) of the points UFONet sees."""
        xyz = self.blobs.get_array(record.blobs[CLOUD]).astype(np.float32, copy=False)
        rng = np.random.default_rng(None if self.seed is None else (self.seed, record.sample_id))
        return xyz, sample_points(xyz, self.config, rng)


class DemonstrationDataset(_StoreDataset):
    """Expert steps: cloud, per-point ground-truth NOCS, action type, fling pair (and its NOCS,
    read off the nearest observed point), pick/place points, and the fling's R_C / R_A."""

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        record: DemoRecord = self.records[index]
        xyz, idx = self._cloud(record)
        nocs = self.blobs.get_array(record.blobs[CLOUD_NOCS]).astype(np.float32, copy=False)
        points = np.asarray(record.points, np.float32).reshape(-1, 3)
        item = {keys.XYZ: torch.from_numpy(xyz[idx]), keys.NOCS_TARGET: torch.from_numpy(nocs[idx]),
                keys.SMOOTHED: torch.tensor(float(record.smoothed)), **_action_targets(record.action, points)}
        fling = item[keys.FLING_XYZ].numpy()
        item[keys.FLING_NOCS] = torch.from_numpy(nocs[_nearest(xyz, fling)])
        rewards = record.rewards if record.rewards is not None else (0.0, 0.0)
        item[keys.SIM_PAIRS] = item[keys.FLING_XYZ][None]  # (1, 2, 3): the executed pair
        item[keys.SIM_R_C_TARGET] = torch.tensor([rewards[0]], dtype=torch.float32)
        item[keys.SIM_R_A_TARGET] = torch.tensor([rewards[1]], dtype=torch.float32)
        item[HAS_REWARD] = torch.tensor(float(record.rewards is not None))
        return item


class FeedbackDataset(_StoreDataset):
    """Annotations: cloud, the annotated action type and points, and the comparisons as pairs of
    world-frame point pairs with label codes (padded in ``collate`` with ``cant_tell``, which
    the preference loss leaves out). The fling pair's NOCS target is not here: it is looked up
    in the network's own detached NOCS at training time (``learner.hybrid.nocs_at``)."""

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        record: FeedbackRecord = self.records[index]
        xyz, idx = self._cloud(record)
        points = np.asarray(record.points, np.float32).reshape(-1, 3)
        pairs = [(first, second) for first, second, _ in record.comparisons]
        shape = (len(pairs), 2, 3)
        return {
            keys.XYZ: torch.from_numpy(xyz[idx]), keys.SMOOTHED: torch.tensor(float(record.smoothed)),
            **_action_targets(record.action, points),
            keys.PREF_PAIRS1: torch.tensor([p[0] for p in pairs], dtype=torch.float32).reshape(shape),
            keys.PREF_PAIRS2: torch.tensor([p[1] for p in pairs], dtype=torch.float32).reshape(shape),
            keys.PREF_LABELS: torch.tensor([c[2] for c in record.comparisons], dtype=torch.int64),
        }

    def recency_weights(self, half_life: float) -> torch.Tensor:
        """Sampling weight of each item: halves every ``half_life`` annotations back from the
        newest, so recent feedback on the current policy is seen most without forgetting the rest."""
        if half_life <= 0:
            raise ValueError(f"half_life={half_life} must be > 0 annotations")
        order = np.argsort(np.argsort([r.annotation_id for r in self.records]))  # rank, 0 = oldest
        age = len(self.records) - 1 - order
        return torch.from_numpy(0.5 ** (age / half_life))


_PREF_KEYS = (keys.PREF_PAIRS1, keys.PREF_PAIRS2, keys.PREF_LABELS)


def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack items into a batch; comparisons are padded to the batch's longest list, the
    padding labelled ``cant_tell`` so no loss or score counts it."""
    batch: dict[str, torch.Tensor] = {}
    for name in items[0]:
        if name in _PREF_KEYS:
            longest = max(max(len(item[name]) for item in items), 1)
            fill = CANT_TELL if name == keys.PREF_LABELS else 0.0
            batch[name] = torch.stack([_pad(item[name], longest, fill) for item in items])
        else:
            batch[name] = torch.stack([item[name] for item in items])
    return batch


def _pad(value: torch.Tensor, length: int, fill: float) -> torch.Tensor:
    pad = value.new_full((length - len(value), *value.shape[1:]), fill)
    return torch.cat([value, pad])


def make_loader(dataset: _StoreDataset, batch_size: int, *, sampler: Sampler | None = None,
                shuffle: bool = False, num_workers: int = 0, drop_last: bool = False) -> DataLoader:
    """The one way the learner batches a dataset: ``collate``, and a pool of ``num_workers``
    processes reading blobs in parallel (0: in this process, as tests and the tiny CPU config do)."""
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, shuffle=shuffle and sampler is None,
                      num_workers=num_workers, collate_fn=collate, drop_last=drop_last,
                      persistent_workers=False)
