"""What the worker hands UFONet and what it gets back: plain numpy, no torch."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy.keys import PRED_INDEX, PRED_NOCS
from store.enums import ActionType
from store.errors import InvalidInput


@dataclass(frozen=True)
class Observation:
    """A masked partial point cloud of the garment.

    xyz: (N, 3) float32, world frame (metres, z up, table at z = 0). rgb: optional (N, 3) uint8.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating):
            raise InvalidInput(f"Observation.xyz must be an (N, 3) float array in metres, got "
                               f"shape {xyz.shape} dtype {xyz.dtype}")
        object.__setattr__(self, "xyz", xyz.astype(np.float32, copy=False))
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != xyz.shape or rgb.dtype != np.uint8:
                raise InvalidInput(f"Observation.rgb must be ({len(xyz)}, 3) uint8, got shape "
                                   f"{rgb.shape} dtype {rgb.dtype}")


# Every action the classifiers can choose, fling aside, has pick and place points (UFONet's
# ACTION_POINTS head, in this order); a Prediction names them "<action>_pick" / "<action>_place".
POINT_ACTIONS: tuple[ActionType, ...] = (ActionType.fold1, ActionType.fold2, ActionType.drag,
                                         ActionType.pick_and_place)
_POINT_FIELDS = tuple(f"{a.value}_{end}" for a in POINT_ACTIONS for end in ("pick", "place"))


def pick_place_fields(points: np.ndarray) -> dict[str, np.ndarray]:
    """UFONet's (len(POINT_ACTIONS), pick/place, arm, xyz) points -> the "<action>_pick/_place" fields."""
    flat = np.asarray(points).reshape(len(_POINT_FIELDS), 2, 3)
    return dict(zip(_POINT_FIELDS, flat))


# fields a prediction logged before the drag and pick-and-place heads lacks; from_dict fills NaN
_LATER_POINT_FIELDS = tuple(f for f in _POINT_FIELDS if not f.startswith("fold"))
_PAIR_MATRICES = ("r_c", "r_a", "r_ca")
_ARRAYS = {  # field -> (shape with K for num_candidates, dtype)
    "candidates_xyz": (("K", 3), np.float32), "candidates_nocs": (("K", 3), np.float32),
    **{name: (("K", "K"), np.float32) for name in _PAIR_MATRICES}, "unsafe": (("K", "K"), np.bool_),
    "best_pair_xyz": ((2, 3), np.float32),
    **{name: ((2, 3), np.float32) for name in _POINT_FIELDS},
}
_PER_POINT = ("point_nocs", "point_index")  # fields logged as blobs, never in to_dict


@dataclass(frozen=True)
class Prediction:
    """Everything UFONet predicted for one observation, as the worker logs it and the app shows it.

    The K x K pair matrices are symmetric with the diagonal set to NaN (a candidate paired with
    itself is no pair); ``to_dict`` writes NaN as JSON ``null`` and ``from_dict`` reads it back.
    Two-row arrays are (left arm, right arm) x xyz in the world frame.

    Fields:
        action_type: an ActionType value string, argmax of the head of the current stage.
        action_probabilities: softmax of that stage's head, ActionType value -> probability
            (unfolding: fling/drag/pick_and_place; folding: drag/fold1/fold2/done).
        smoothed_score: sigmoid of the smoothed logit; ``is_smoothed`` when above the threshold (0.1).
        candidates_xyz, candidates_nocs: (K, 3) fling keypoint candidates; ``Policy.predict`` puts
            each xyz on an observed point (see ``Policy``).
        r_c, r_a, r_ca: (K, K) float32 pair scores; unsafe: (K, K) bool, pairs closer than the
            configured minimum (the diagonal counts as unsafe).
        best_pair: (i, j), i < j, the safe pair of highest R_CA (the widest pair when every pair
            is unsafe); best_pair_xyz (2, 3) its candidates.
        fold1_pick, fold1_place, fold2_pick, fold2_place, drag_pick, drag_place,
            pick_and_place_pick, pick_and_place_place: (2, 3) each (``pick_place`` reads them by
            action). Read from a dict logged before drag and pick-and-place had heads, those are NaN.
        alignment_weight: (K, K) float32 per-pair beta of R_CA = (1 - beta) R_C + beta R_A when
            the model learns it (diagonal NaN), else None (the configured constant applies).
        sample_seed: the seed ``policy.preprocess.sample_points`` drew the input points with, so
            ``sample_points(observation.xyz, config, rng=sample_seed)`` reproduces ``point_index``.
        point_nocs: (N, 3) float32 predicted NOCS of the N input points; point_index: (N,) int32
            their rows in the observation's xyz. Not in ``to_dict``: ``arrays()`` hands them to the
            blob store under ``policy.keys.PREDICTION_ARRAYS``; None when not kept.
    """

    action_type: str
    action_probabilities: dict[str, float]
    smoothed_score: float
    is_smoothed: bool
    candidates_xyz: np.ndarray
    candidates_nocs: np.ndarray
    r_c: np.ndarray
    r_a: np.ndarray
    r_ca: np.ndarray
    unsafe: np.ndarray
    best_pair: tuple[int, int]
    best_pair_xyz: np.ndarray
    fold1_pick: np.ndarray
    fold1_place: np.ndarray
    fold2_pick: np.ndarray
    fold2_place: np.ndarray
    drag_pick: np.ndarray
    drag_place: np.ndarray
    pick_and_place_pick: np.ndarray
    pick_and_place_place: np.ndarray
    alignment_weight: np.ndarray | None = None
    sample_seed: int | None = None
    point_nocs: np.ndarray | None = None
    point_index: np.ndarray | None = None

    def __post_init__(self) -> None:
        ActionType(self.action_type)
        k = len(self.candidates_xyz)
        for name, (shape, dtype) in _ARRAYS.items():
            self._set_array(name, tuple(k if s == "K" else s for s in shape), dtype)
        if self.alignment_weight is not None:
            self._set_array("alignment_weight", (k, k), np.float32)
        for name in (*_PAIR_MATRICES, *(("alignment_weight",) if self.alignment_weight is not None else ())):
            _check_pair_matrix(name, getattr(self, name))
        if not (np.array_equal(self.unsafe, self.unsafe.T) and np.diag(self.unsafe).all()):
            raise InvalidInput("Prediction.unsafe must be symmetric with a True diagonal")
        i, j = self.best_pair
        if not 0 <= i < j < k:
            raise InvalidInput(f"Prediction.best_pair must be (i, j) with 0 <= i < j < {k}, got {self.best_pair}")
        object.__setattr__(self, "best_pair", (int(i), int(j)))
        if self.sample_seed is not None:
            object.__setattr__(self, "sample_seed", int(self.sample_seed))
        self._check_per_point()

    def _set_array(self, name: str, shape: tuple[int, ...], dtype: type) -> None:
        value = np.asarray(getattr(self, name), dtype=dtype)
        if value.shape != shape:
            raise InvalidInput(f"Prediction.{name} must have shape {shape}, got {value.shape}")
        object.__setattr__(self, name, value)

    def _check_per_point(self) -> None:
        if (self.point_nocs is None) != (self.point_index is None):
            raise InvalidInput("Prediction.point_nocs and point_index come together or not at all")
        if self.point_index is None:
            return
        n = len(self.point_index)
        self._set_array("point_index", (n,), np.int32)
        self._set_array("point_nocs", (n, 3), np.float32)
        if n and self.point_index.min() < 0:
            raise InvalidInput("Prediction.point_index must index the observation's points (>= 0)")

    def pick_place(self, action: ActionType | str) -> tuple[np.ndarray, np.ndarray]:
        """(pick (2, 3), place (2, 3)) of one of ``POINT_ACTIONS``, rows (left arm, right arm)."""
        action = ActionType(action)
        if action not in POINT_ACTIONS:
            raise InvalidInput(f"{action.value} has no pick and place points; these do: "
                               f"{', '.join(a.value for a in POINT_ACTIONS)}")
        return getattr(self, f"{action.value}_pick"), getattr(self, f"{action.value}_place")

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-point arrays to log as blobs, by their names in ``policy.keys``; {} if not kept."""
        if self.point_index is None:
            return {}
        return {PRED_NOCS: self.point_nocs, PRED_INDEX: self.point_index}

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe, without the per-point arrays (see ``arrays``): arrays become nested lists,
        NaN becomes None."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in _PER_POINT:
                continue
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value = _nan_to_none(value.tolist())
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> Prediction:
        """Inverse of ``to_dict``; ``arrays`` are the blobs ``arrays()`` gave, when loaded.

        Raises ``InvalidInput`` for a missing or unknown field, a pair matrix that is not symmetric
        or whose diagonal is not null, or a wrong shape."""
        values = dict(data)
        for name in _LATER_POINT_FIELDS:
            values.setdefault(name, [[math.nan] * 3] * 2)
        fields = {f.name for f in dataclasses.fields(cls)} - set(_PER_POINT)
        missing = sorted(fields - set(values) - {"alignment_weight", "sample_seed"})
        unknown = sorted(set(values) - fields)
        if missing or unknown:
            raise InvalidInput(f"not a Prediction dict: missing {missing}, unknown {unknown}")
        for name in (*_ARRAYS, "alignment_weight"):
            if values.get(name) is not None:
                dtype = _ARRAYS[name][1] if name in _ARRAYS else np.float32
                values[name] = np.array(_none_to_nan(values[name]), dtype=dtype)
        values["best_pair"] = tuple(values["best_pair"])
        arrays = arrays or {}
        return cls(**values, point_nocs=arrays.get(PRED_NOCS), point_index=arrays.get(PRED_INDEX))


def best_safe_pair(r_ca: np.ndarray, unsafe: np.ndarray, dist: np.ndarray) -> tuple[int, int]:
    """``Prediction.best_pair``'s rule: the highest-R_CA safe pair (i < j); if none is safe, the widest.
    Here, not in ``policy.policy``, so code that builds predictions need not import torch."""
    upper = np.triu(np.ones_like(unsafe), k=1)
    score = np.where(upper & ~unsafe, r_ca, -np.inf)
    if not np.isfinite(score).any():
        score = np.where(upper, dist, -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    return int(i), int(j)


def _check_pair_matrix(name: str, m: np.ndarray) -> None:
    """A pair score matrix is symmetric (a pair is unordered) with a NaN diagonal (no self-pairs)."""
    if not np.isnan(np.diag(m)).all():
        raise InvalidInput(f"Prediction.{name} must have a NaN (null) diagonal: a candidate is no pair with itself")
    off = ~np.eye(len(m), dtype=bool)
    if not np.isfinite(m[off]).all():
        raise InvalidInput(f"Prediction.{name} must be finite off the diagonal")
    if not np.allclose(m, m.T, rtol=1e-5, atol=1e-6, equal_nan=True):
        raise InvalidInput(f"Prediction.{name} must be symmetric: pair (i, j) is pair (j, i)")


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


def _none_to_nan(value: Any) -> Any:
    if isinstance(value, list):
        return [_none_to_nan(v) for v in value]
    return math.nan if value is None else value
