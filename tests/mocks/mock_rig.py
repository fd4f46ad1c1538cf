"""A mock rig (as LeRobot's tests/mocks/mock_robot.py is for its Robot) and store helpers for the
worker's tests: the episode loop and the worker run against it without the cloth simulator."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from factories import make_garment

from policy import TINY, UFONet, checkpoint_bytes
from robot_worker.rig import Frame
from store.checkpoints import add_checkpoint, publish_checkpoint
from store.enums import Backend, GarmentCategory, InitRecipe, RoundPolicy
from store.rounds import RoundSpec, start_round

IMAGE = (24, 32)


@dataclasses.dataclass
class MockOutcome:
    ok: bool = True
    reason: str = ""


@dataclasses.dataclass
class MockMetrics:
    coverage: float
    iou: float
    fold1: bool
    fold2: bool

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class MockRig:
    """A flat 0.5 m x 0.6 m sheet of points that primitives move rigidly: a fling or a
    pick-and-place moves it by the mean of (place - pick) (a fling recentres it), a drag likewise.
    Arms reach every point with y below ``reach_y``. Every pick-and-place "takes" the next fold
    (fold1, then fold2) in ``folds``, which tests may reset. ``calls`` records what
    ran; ``on_execute(rig, n)`` runs after the n-th primitive (tests use it to act mid-episode)."""

    def __init__(self, seed: int = 0, offset: tuple[float, float] = (0.0, 0.0), reach_y: float = 1.0,
                 points: int = 3000) -> None:
        rng = np.random.default_rng(seed)
        self.cloud = np.column_stack([rng.uniform(-0.25, 0.25, points) + offset[0],
                                      rng.uniform(-0.3, 0.3, points) + offset[1],
                                      rng.uniform(0.0, 0.01, points)]).astype(np.float32)
        self.reach_y = reach_y
        self.calls: list[tuple[str, np.ndarray]] = []
        self.folds = [False, False]
        self.on_execute: Callable[[MockRig, int], None] | None = None
        self.recipe: InitRecipe | None = None

    def reset(self, recipe=None):
        self.recipe = InitRecipe(recipe or InitRecipe.random_lift)
        return self.recipe, MockOutcome()

    def observe(self) -> Frame:
        n = len(self.cloud)
        mask = np.zeros(IMAGE, bool)
        mask.flat[: min(n, mask.size)] = True
        return Frame(rgb=np.full(IMAGE + (3,), 90, np.uint8), depth=np.full(IMAGE, 1.8, np.float32), mask=mask,
                     points_xyz=self.cloud.copy(), points_rgb=np.full((n, 3), 200, np.uint8),
                     points_nocs=np.zeros((n, 3), np.float32), points_vertex=np.arange(n, dtype=np.int32),
                     intrinsics=np.eye(3), extrinsics=np.eye(4))

    @property
    def positions(self) -> np.ndarray:
        """The "cloth state" a simulator would log as sim_state: here the sheet's points."""
        return self.cloud

    def reachable(self, point) -> bool:
        return float(point[1]) < self.reach_y

    def _run(self, name: str, picks: list, places: list) -> MockOutcome:
        self.calls.append((name, np.array(picks + places)))
        if name == "fling":
            self.cloud[:, :2] -= self.cloud[:, :2].mean(axis=0)
        else:
            shift = np.mean([np.asarray(q) - np.asarray(p) for p, q in zip(picks, places)], axis=0)
            self.cloud[:, :2] += shift[:2]
        if name == "pick_and_place" and not all(self.folds):
            self.folds[self.folds.index(False)] = True
        if self.on_execute is not None:
            self.on_execute(self, len(self.calls))
        return MockOutcome()

    def fling(self, p1, p2):
        return self._run("fling", [p1, p2], [])

    def pick_and_place(self, p1, q1, p2=None, q2=None):
        return self._run("pick_and_place", [p1, p2], [q1, q2])

    def drag(self, p1, q1, p2=None, q2=None):
        return self._run("drag", [p1, p2], [q1, q2])

    def metrics(self) -> MockMetrics:
        return MockMetrics(0.5, 0.4, *self.folds)


def publish_tiny(db, blobs, category=GarmentCategory.long_sleeve, seed: int = 0) -> int:
    """Publish an untrained tiny UFONet for a category; returns its version."""
    torch.manual_seed(seed)
    data = checkpoint_bytes(UFONet(TINY))
    version = add_checkpoint(db, blobs, data, category=category, config_name="tiny").version
    publish_checkpoint(db, version, actor="test")
    return version


def sim_garment(db, name: str = "sim-ls-000", category: str = "long_sleeve"):
    """A garment row with simulator template parameters (as ``foldloop sim garments`` writes)."""
    from robot_worker.sim.garment import garment_set
    from store.models import Garment

    template = garment_set(category, "train", 1)[0]
    garment = make_garment(db, name=name, category=GarmentCategory(category))
    with db.transaction() as session:
        session.get(Garment, garment.id).template_params = template.params
    return garment


def start(db, garment, episodes: int = 3, policy: RoundPolicy = RoundPolicy.checkpoint,
          backend: Backend = Backend.sim, exploration: float = 0.05, seed: int = 1, **kwargs):
    spec = RoundSpec(category=garment.category, garment_ids=[garment.id], target_episodes=episodes,
                     backend=backend, policy=policy, exploration_rate=exploration, seed=seed, **kwargs)
    return start_round(db, spec, actor="test")


def synthetic_frame(seed: int = 0, clutter: bool = True, shift: float = 0.0):
    """A real-looking RGB-D frame from an overhead camera 1.2 m above a table: a crumpled blue
    0.5 m x 0.6 m garment (1-4 cm high) at the centre (moved ``shift`` m along x), and, with
    ``clutter``, a green box 8 cm high beside it. Returns (rgb, depth, intrinsics, extrinsics,
    garment_mask); depth has 1 mm noise, colours a little too."""
    rng = np.random.default_rng(seed)
    h, w, f, height = 240, 320, 300.0, 1.2
    intrinsics = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = np.diag([1.0, -1.0, -1.0])
    extrinsics[2, 3] = height
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u + 0.5 - w / 2) * height / f, -(v + 0.5 - h / 2) * height / f  # on the table plane
    z = np.zeros((h, w))
    rgb = np.empty((h, w, 3), np.float64)
    rgb[:] = (150, 130, 105)
    garment = (np.abs(x - shift) < 0.25) & (np.abs(y) < 0.3)
    z[garment] = 0.01 + 0.015 * (1 + np.sin(9 * x[garment]) * np.cos(7 * y[garment]))
    rgb[garment] = (40, 90, 200)
    if clutter:
        box = (x > 0.45) & (x < 0.58) & (y > 0.15) & (y < 0.3)
        z[box] = 0.08
        rgb[box] = (60, 170, 70)
    depth = (height - z + rng.normal(0, 0.001, z.shape)).astype(np.float32)
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    return rgb, depth, intrinsics, extrinsics, garment


def write_frames(folder, count: int, seed: int = 0, masks: bool = True) -> None:
    """``count`` synthetic frames as .npz files in ``folder`` (the replay backend's folder format)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        rgb, depth, intrinsics, extrinsics, garment = synthetic_frame(seed + i, clutter=not masks, shift=0.02 * i)
        arrays = dict(rgb=rgb, depth=depth, intrinsics=intrinsics, extrinsics=extrinsics)
        if masks:
            arrays["mask"] = garment
        np.savez(folder / f"{i:03d}.npz", **arrays)
