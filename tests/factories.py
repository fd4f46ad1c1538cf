"""Realistic store contents for tests of the web app, the export and the learner: accounts, a
round with episodes, and samples whose arrays and prediction look like a worker's.

The garment is a flat T-shirt-shaped cloud on the table (world frame, metres, z up) seen by an
overhead camera; the prediction has K fling candidates on the cloud and K×K scores, in the
shape of ``Prediction.to_dict()``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import select

from policy.types import POINT_ACTIONS, Prediction, best_safe_pair, pick_place_fields
from store.accounts import create_user
from store.blobs import BlobStore
from store.db import Database
from store.enums import ActionType, Backend, GarmentCategory, Role, Split
from store.models import Episode, Garment, Sample, User
from store.questions import UNSAFE_PAIR_DISTANCE_M
from store.rounds import RoundSpec, claim_next_episode, start_round
from store.samples import SampleFields, log_sample

PASSWORD = "correct-horse-battery"
IMAGE_SHAPE = (480, 640)
CAMERA_HEIGHT = 1.2
FOCAL = 600.0


@dataclass
class Accounts:
    admin: User
    operator: User
    annotators: list[User]


def make_accounts(db: Database, annotators: int = 2) -> Accounts:
    return Accounts(
        admin=create_user(db, "admin", PASSWORD, Role.admin),
        operator=create_user(db, "operator", PASSWORD, Role.operator),
        annotators=[create_user(db, f"annotator{i}", PASSWORD, Role.annotator) for i in range(annotators)],
    )


def make_garment(db: Database, name: str = "ls-train-000", category: GarmentCategory = GarmentCategory.long_sleeve) -> Garment:
    with db.transaction() as session:
        garment = Garment(name=name, category=category, split=Split.train, width_m=0.7, length_m=0.75,
                          material="cotton")
        session.add(garment)
    return garment


def tshirt_cloud(rng: np.random.Generator, n: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 world points of a flat shirt at the table centre and (n, 3) uint8 colours."""
    body = np.column_stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.35, 0.30, n)])
    sleeve = rng.random(n) < 0.3
    side = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    body[sleeve, 0] = side[sleeve] * rng.uniform(0.25, 0.55, sleeve.sum())
    body[sleeve, 1] = rng.uniform(0.10, 0.30, sleeve.sum())
    xyz = np.column_stack([body, rng.uniform(0.0, 0.01, n)]).astype(np.float32)
    rgb = np.clip(np.array([40, 90, 200]) + rng.normal(0, 12, (n, 3)), 0, 255).astype(np.uint8)
    return xyz, rgb


def camera() -> dict:
    intrinsics = [[FOCAL, 0.0, IMAGE_SHAPE[1] / 2], [0.0, FOCAL, IMAGE_SHAPE[0] / 2], [0.0, 0.0, 1.0]]
    # camera looks straight down from CAMERA_HEIGHT: x right, y down (world -y), z into the table
    extrinsics = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, CAMERA_HEIGHT], [0.0, 0.0, 0.0, 1.0]]
    return {"intrinsics": intrinsics, "extrinsics": extrinsics, "width": IMAGE_SHAPE[1], "height": IMAGE_SHAPE[0]}


def render(xyz: np.ndarray, rgb: np.ndarray) -> dict[str, np.ndarray]:
    """Top-down RGB, depth (metres, float32) and mask images of the cloud."""
    height, width = IMAGE_SHAPE
    u = np.clip((xyz[:, 0] * FOCAL / CAMERA_HEIGHT + width / 2).astype(int), 0, width - 1)
    v = np.clip((-xyz[:, 1] * FOCAL / CAMERA_HEIGHT + height / 2).astype(int), 0, height - 1)
    image = np.full((height, width, 3), 200, np.uint8)
    depth = np.full((height, width), CAMERA_HEIGHT, np.float32)
    mask = np.zeros((height, width), bool)
    image[v, u] = rgb
    depth[v, u] = CAMERA_HEIGHT - xyz[:, 2]
    mask[v, u] = True
    return {"image": image, "depth": depth, "mask": mask}


def prediction(xyz: np.ndarray, rng: np.random.Generator, k: int = 8) -> dict:
    """A fling prediction with K candidates on the cloud, K×K scores and pick/place points of
    every action on the cloud, as the worker logs it (``Prediction.to_dict()``)."""
    candidates = xyz[rng.choice(len(xyz), k, replace=False)]
    r_c = rng.normal(0, 1, (k, k)).astype(np.float32)
    r_a = rng.normal(0, 1, (k, k)).astype(np.float32)
    r_c, r_a = (r_c + r_c.T) / 2, (r_a + r_a.T) / 2
    r_ca = 0.7 * r_c + 0.3 * r_a  # alignment_weight 0.3, as UFONetConfig
    dist = np.linalg.norm(candidates[:, None] - candidates[None], axis=-1)
    unsafe = (dist < UNSAFE_PAIR_DISTANCE_M) | np.eye(k, dtype=bool)
    for matrix in (r_c, r_a, r_ca):
        np.fill_diagonal(matrix, np.nan)
    i, j = best_safe_pair(r_ca, unsafe, dist)  # the policy's own rule, widest-pair fallback included
    points = xyz[rng.choice(len(xyz), (len(POINT_ACTIONS), 2, 2))]  # (action, pick/place, arm, xyz)
    return Prediction(
        action_type=ActionType.fling.value,
        action_probabilities={"fling": 0.8, "drag": 0.1, "pick_and_place": 0.1},
        smoothed_score=0.04,
        is_smoothed=False,
        candidates_xyz=candidates,
        candidates_nocs=rng.random((k, 3)),
        r_c=r_c,
        r_a=r_a,
        r_ca=r_ca,
        unsafe=unsafe,
        best_pair=(i, j),
        best_pair_xyz=candidates[[i, j]],
        **pick_place_fields(points),
        sample_seed=int(rng.integers(2**31)),
    ).to_dict()


def make_samples(
    db: Database,
    blobs: BlobStore,
    count: int,
    *,
    points: int = 20_000,
    seed: int = 0,
    garment: Garment | None = None,
    worker: str = "sim-0",
) -> list[Sample]:
    """One running round, one claimed episode, ``count`` logged fling samples."""
    rng = np.random.default_rng(seed)
    garment = garment or make_garment(db)
    start_round(db, RoundSpec(name="test round", category=garment.category, garment_ids=[garment.id],
                              target_episodes=1, backend=Backend.sim, seed=seed), actor="test")
    episode = claim_next_episode(db, worker)
    assert episode is not None
    samples = []
    for step in range(count):
        xyz, rgb = tshirt_cloud(rng, points)
        predicted = prediction(xyz, rng)
        pair = predicted["best_pair"]
        samples.append(
            log_sample(
                db,
                blobs,
                episode.id,
                step,
                {"xyz": xyz, "rgb": rgb, **render(xyz, rgb)},
                SampleFields(
                    camera=camera(),
                    prediction=predicted,
                    checkpoint_version=None,
                    action_type=ActionType.fling,
                    action_points=[predicted["candidates_xyz"][pair[0]], predicted["candidates_xyz"][pair[1]]],
                    metrics_before={"coverage": 0.5 + 0.02 * step, "iou": 0.4},
                    metrics_after={"coverage": 0.55 + 0.02 * step, "iou": 0.45},
                    uncertainty=float(rng.random()),
                ),
            )
        )
    return samples


class CountedCloud(np.ndarray):
    """A cloud that counts the coordinates its subtractions touch: the work of measuring points against it."""

    touched = 0

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if ufunc is np.subtract:
            CountedCloud.touched += max(np.size(value) for value in inputs)
        plain = [np.asarray(value) if isinstance(value, CountedCloud) else value for value in inputs]
        return getattr(ufunc, method)(*plain, **kwargs)


def round_episodes(db: Database, round_id: int) -> list[Episode]:
    """A round's episodes, in their order within the round."""
    with db.session() as session:
        return list(session.scalars(select(Episode).where(Episode.round_id == round_id).order_by(Episode.index)))


def episode_samples(db: Database, episode_id: int) -> list[Sample]:
    """An episode's samples, step by step."""
    with db.session() as session:
        return list(session.scalars(select(Sample).where(Sample.episode_id == episode_id).order_by(Sample.step)))
