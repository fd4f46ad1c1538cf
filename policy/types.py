"""What the worker hands UFONet and what it gets back: plain numpy, no torch."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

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


_ARRAYS = {  # field -> (shape with K for num_candidates, dtype)
    "candidates_xyz": (("K", 3), np.float32), "candidates_nocs": (("K", 3), np.float32),
    "r_c": (("K", "K"), np.float32), "r_a": (("K", "K"), np.float32),
    "r_ca": (("K", "K"), np.float32), "unsafe": (("K", "K"), np.bool_),
    "best_pair_xyz": ((2, 3), np.float32),
    "fold1_pick": ((2, 3), np.float32), "fold1_place": ((2, 3), np.float32),
    "fold2_pick": ((2, 3), np.float32), "fold2_place": ((2, 3), np.float32),
}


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
        candidates_xyz, candidates_nocs: (K, 3) fling keypoint candidates.
        r_c, r_a, r_ca: (K, K) float32 pair scores; unsafe: (K, K) bool, pairs closer than 0.15 m
            (the diagonal counts as unsafe).
        best_pair: (i, j), i < j, the safe pair of highest R_CA (the widest pair when every pair
            is unsafe); best_pair_xyz (2, 3) its candidates.
        fold1_pick, fold1_place, fold2_pick, fold2_place: (2, 3).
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

    def __post_init__(self) -> None:
        ActionType(self.action_type)
        k = len(self.candidates_xyz)
        for name, (shape, dtype) in _ARRAYS.items():
            value = np.asarray(getattr(self, name), dtype=dtype)
            want = tuple(k if s == "K" else s for s in shape)
            if value.shape != want:
                raise InvalidInput(f"Prediction.{name} must have shape {want}, got {value.shape}")
            object.__setattr__(self, name, value)
        i, j = self.best_pair
        if not 0 <= i < j < k:
            raise InvalidInput(f"Prediction.best_pair must be (i, j) with 0 <= i < j < {k}, got {self.best_pair}")
        object.__setattr__(self, "best_pair", (int(i), int(j)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: arrays become nested lists, NaN becomes None."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value = _nan_to_none(value.tolist())
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Prediction:
        values = dict(data)
        for name, (_, dtype) in _ARRAYS.items():
            values[name] = np.array(_none_to_nan(values[name]), dtype=dtype)
        values["best_pair"] = tuple(values["best_pair"])
        return cls(**values)


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


def _none_to_nan(value: Any) -> Any:
    if isinstance(value, list):
        return [_none_to_nan(v) for v in value]
    return math.nan if value is None else value
