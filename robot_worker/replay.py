"""The replay backend: recorded observations instead of a rig; nothing is executed.

A ``ReplayRig`` hands the worker the frames of one recorded episode in order and records what
the policy would have done (every step is logged as usual, so a new checkpoint can be judged on
old data, or annotated). Recordings come from

- an MCAP export (``foldloop export mcap``), read with ``export.mcap_reader``: one recording per
  exported episode, its samples' frames in step order, with their recorded metrics; or
- a folder of ``.npz`` frames (one recording), or of sub-folders of them (one recording each):
  each file holds ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 m, ``intrinsics`` (3, 3) and
  camera-to-world ``extrinsics`` (4, 4), optionally ``mask`` (H, W) bool. Without a mask the
  garment is segmented by ``robot_worker.segment`` (a real camera's frame); the points are the
  mask's pixels back-projected.

Episode ``i`` of a replay round replays recording ``i`` modulo their number.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from robot_worker.rig import Frame, RigStopped, frame_from_image
from robot_worker.segment import Segmenter, segment_garment
from store.enums import InitRecipe
from store.errors import InvalidInput


@dataclass(frozen=True)
class ReplayOutcome:
    ok: bool = True
    reason: str = ""


@dataclass(frozen=True)
class RecordedMetrics:
    """A recorded sample's metrics, where the recording has them (simulated recordings)."""

    coverage: float
    iou: float
    fold1: bool = False
    fold2: bool = False
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None) -> RecordedMetrics | None:
        if not values or "coverage" not in values or "iou" not in values:
            return None
        known = {"coverage", "iou", "fold1", "fold2"}
        return cls(float(values["coverage"]), float(values["iou"]), bool(values.get("fold1", False)),
                   bool(values.get("fold2", False)), {k: v for k, v in values.items() if k not in known})

    def as_dict(self) -> dict[str, Any]:
        return {**self.extra, "coverage": self.coverage, "iou": self.iou, "fold1": self.fold1, "fold2": self.fold2}


@dataclass(frozen=True)
class Recorded:
    frame: Frame
    before: RecordedMetrics | None = None
    after: RecordedMetrics | None = None


class ReplayRig:
    """A ``Rig`` over one recording: ``observe`` gives the next frame, primitives run nothing,
    every point counts as reachable (nothing moves, so no drag is needed), ``metrics`` are the
    recorded ones. The recording running out raises ``RigStopped``."""

    def __init__(self, frames: list[Recorded]) -> None:
        if not frames:
            raise InvalidInput("a replay needs at least one recorded frame")
        self.frames = frames
        self.position = 0

    @classmethod
    def open(cls, source: str | Path, index: int) -> ReplayRig:
        """The rig for episode ``index`` of a replay round over ``source`` (see the module)."""
        recordings = load_recordings(Path(source))
        return cls(recordings[index % len(recordings)])

    def reset(self, recipe: InitRecipe | str | None = None) -> tuple[InitRecipe, ReplayOutcome]:
        self.position = 0
        return InitRecipe(recipe or InitRecipe.random_lift), ReplayOutcome(True, "recorded: the garment was set up then")

    def observe(self) -> Frame:
        if self.position >= len(self.frames):
            raise RigStopped(f"the recording ends after {len(self.frames)} frames")
        return self.frames[self.position].frame

    def reachable(self, point: np.ndarray) -> bool:
        return True

    def _advance(self) -> ReplayOutcome:
        self.position += 1
        return ReplayOutcome(True, "replay: recorded what the policy would do, executed nothing")

    def fling(self, p1: np.ndarray, p2: np.ndarray) -> ReplayOutcome:
        return self._advance()

    def pick_and_place(self, p1, q1, p2=None, q2=None) -> ReplayOutcome:
        return self._advance()

    def drag(self, p1, q1, p2=None, q2=None) -> ReplayOutcome:
        return self._advance()

    def metrics(self) -> RecordedMetrics | None:
        if self.position < len(self.frames):
            return self.frames[self.position].before
        return self.frames[-1].after


@lru_cache(maxsize=2)
def load_recordings(source: Path) -> list[list[Recorded]]:
    """Every recording of an MCAP export or a frame folder (read once per process)."""
    if source.is_dir():
        folders = sorted(p for p in source.iterdir() if p.is_dir()) or [source]
        recordings = [[_npz_frame(path) for path in sorted(folder.glob("*.npz"))] for folder in folders]
    elif source.is_file():
        recordings = _mcap_recordings(source)
    else:
        raise InvalidInput(f"no recording at {source}")
    recordings = [frames for frames in recordings if frames]
    if not recordings:
        raise InvalidInput(f"{source} holds no recorded frames")
    return recordings


def _npz_frame(path: Path, segmenter: Segmenter = segment_garment) -> Recorded:
    with np.load(path, allow_pickle=False) as data:
        missing = {"rgb", "depth", "intrinsics", "extrinsics"} - set(data.files)
        if missing:
            raise InvalidInput(f"{path}: a frame needs {', '.join(sorted(missing))}")
        rgb, depth = data["rgb"].astype(np.uint8), data["depth"].astype(np.float32)
        intrinsics, extrinsics = data["intrinsics"].astype(float), data["extrinsics"].astype(float)
        mask = data["mask"].astype(bool) if "mask" in data.files else segmenter(rgb, depth, intrinsics, extrinsics)
    return Recorded(frame_from_image(rgb, depth, mask, intrinsics, extrinsics))


def _mcap_recordings(path: Path) -> list[list[Recorded]]:
    from export.mcap_reader import iter_samples

    episodes: dict[int, list[tuple[int, Recorded]]] = {}
    for sample in iter_samples(path):
        record, arrays, camera = sample.record, sample.arrays, sample.record.camera or {}
        if not {"xyz", "image", "depth", "mask"} <= set(arrays) or "intrinsics" not in camera:
            continue  # a sample without a whole observation cannot be replayed
        n = len(arrays["xyz"])
        frame = Frame(
            rgb=arrays["image"], depth=arrays["depth"], mask=arrays["mask"].astype(bool),
            points_xyz=arrays["xyz"].astype(np.float32),
            points_rgb=arrays["rgb"] if "rgb" in arrays else np.zeros((n, 3), np.uint8),
            points_nocs=arrays.get("nocs"), points_vertex=arrays.get("vertex"),
            intrinsics=np.asarray(camera["intrinsics"], float), extrinsics=np.asarray(camera["extrinsics"], float),
        )
        recorded = Recorded(frame, RecordedMetrics.from_dict(record.metrics_before),
                            RecordedMetrics.from_dict(record.metrics_after))
        episodes.setdefault(record.episode_id, []).append((record.step, recorded))
    return [[recorded for _, recorded in sorted(steps, key=lambda s: s[0])] for _, steps in sorted(episodes.items())]
