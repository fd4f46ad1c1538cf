import dataclasses

import numpy as np
import pytest

from policy.config import TINY
from policy.preprocess import sample_points
from store.errors import InvalidInput


def test_exactly_n_points_one_per_voxel_and_seeded(cloud):
    idx = sample_points(cloud, TINY, rng=3)
    assert idx.shape == (4000,) and idx.dtype == np.int64
    voxels = np.floor(cloud[idx] / TINY.voxel_size).astype(np.int64)
    assert len(np.unique(voxels, axis=0)) == 4000  # plenty of voxels: no repeats
    assert np.array_equal(idx, sample_points(cloud, TINY, rng=3))
    assert not np.array_equal(idx, sample_points(cloud, TINY, rng=4))


def test_few_voxels_are_padded_by_repetition(cloud):
    small = cloud[:1500]
    idx = sample_points(small, TINY, rng=0)
    assert idx.shape == (4000,)
    unique = np.unique(idx)
    voxels = np.floor(small[unique] / TINY.voxel_size).astype(np.int64)
    assert len(np.unique(voxels, axis=0)) == len(unique) <= 1500


def test_too_few_points_and_bad_shapes_are_clear_errors(cloud):
    with pytest.raises(InvalidInput, match="only 100 occupied 2 mm voxels.*at least 500"):
        sample_points(cloud[:100], TINY)
    with pytest.raises(InvalidInput, match="\\(M, 3\\)"):
        sample_points(cloud[:, :2], TINY)


def test_non_finite_points_are_dropped(cloud):
    dirty = cloud.copy()
    dirty[::2] = np.nan
    idx = sample_points(dirty, dataclasses.replace(TINY, num_points=1000), rng=0)
    assert np.isfinite(dirty[idx]).all()


def test_a_cloud_too_wide_to_voxelise_is_a_clear_error(cloud):
    wide = cloud[:15000].copy()  # under num_presample: every point is kept
    wide[:3] = [[-1e6, -1e6, 0.0], [1e6, 1e6, 1e6], [0.0, 1e6, -1e6]]
    with pytest.raises(InvalidInput, match="too large to voxelise at 2 mm"):
        sample_points(wide, TINY, rng=0)
