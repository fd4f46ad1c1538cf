"""Masked partial cloud -> exactly N points, the same way for training, inference and replay."""

from __future__ import annotations

import numpy as np

from policy.config import UFONetConfig
from store.errors import InvalidInput


def sample_points(xyz: np.ndarray, config: UFONetConfig,
                  rng: np.random.Generator | int | None = None) -> np.ndarray:
    """Indices of the N points UFONet sees, into ``xyz``.

    Random sample of ``num_presample`` -> one random point per ``voxel_size`` voxel -> exactly
    ``num_points`` (a random subset, or every voxel plus random repeats when there are fewer).
    Index the cloud's other per-point arrays (rgb, NOCS targets) with the result.

    Args:
        xyz: (M, 3) masked garment points, world frame, metres. Non-finite rows are dropped.
        rng: a seed or Generator for reproducible tests and replay; ``None`` draws fresh randomness.
    Returns:
        (N,) int64 indices.
    Raises:
        InvalidInput: wrong shape, or fewer than ``min_points`` occupied voxels.
    """
    if not isinstance(xyz, np.ndarray) or xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InvalidInput(f"point cloud must be an (M, 3) array in metres, got "
                           f"{getattr(xyz, 'shape', type(xyz).__name__)}")
    gen = np.random.default_rng(rng)
    idx = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    if len(idx) > config.num_presample:
        idx = gen.choice(idx, config.num_presample, replace=False)
    idx = gen.permutation(idx)  # the first point of each voxel below is then a random one
    _, first = np.unique(_voxel_keys(xyz[idx], config.voxel_size), return_index=True)
    idx = idx[np.sort(first)]
    if len(idx) < config.min_points:
        raise InvalidInput(f"only {len(idx)} occupied {config.voxel_size * 1000:g} mm voxels in the "
                           f"cloud; UFONet needs at least {config.min_points}")
    n = config.num_points
    if len(idx) >= n:
        return gen.choice(idx, n, replace=False)
    return np.concatenate([idx, gen.choice(idx, n - len(idx), replace=True)])


def _voxel_keys(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, 3) world-frame points -> (M,) int64, equal exactly for points in the same voxel.

    One int64 per point, because ``np.unique(..., axis=0)`` on (M, 3) rows is ~5x slower."""
    grid = np.floor(xyz / voxel_size).astype(np.int64)  # (M, 3)
    if len(grid) == 0:
        return np.zeros(0, np.int64)
    grid -= grid.min(axis=0)
    span = grid.max(axis=0) + 1  # (3,)
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0 ** 62:
        raise InvalidInput(f"point cloud spans {span * voxel_size} m: too large to voxelise at "
                           f"{voxel_size * 1000:g} mm")
    return (grid[:, 0] * span[1] + grid[:, 1]) * span[2] + grid[:, 2]
