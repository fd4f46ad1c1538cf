"""Segmenting the garment out of a real RGB-D frame, for rigs whose camera does not know the cloth.

The default ``segment_garment`` follows the usual tabletop recipe: back-project the depth image
to the world frame, find the table as the dominant plane (open3d RANSAC), keep what lies a little
above it (depth thresholds) and differs in colour from the table (colour threshold), then keep
only the largest connected blob, so clutter beside the garment (a cup, a cable) is dropped. A lab
with a learned segmenter passes any callable of the ``Segmenter`` shape instead.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Segmenter = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # rgb, depth, K, T -> mask


@dataclass(frozen=True)
class SegmentConfig:
    """Args:
        plane_threshold: RANSAC inlier distance to the table plane (m).
        min_height, max_height: a garment point lies this far above the table plane (m).
        colour_threshold: least distance in RGB (0-255) from the table's median colour.
        cluster_eps: points this close (m) belong to one blob (DBSCAN on a 1 cm voxel grid).
        plane_sample: depth points handed to RANSAC (subsampled for speed).
    """

    plane_threshold: float = 0.006
    min_height: float = 0.004
    max_height: float = 0.4
    colour_threshold: float = 40.0
    cluster_eps: float = 0.025
    plane_sample: int = 20_000


def back_project_image(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """(H, W, 3) world-frame points of every pixel (pixel centres; camera-to-world ``extrinsics``);
    NaN where the depth is missing (0 or not finite)."""
    if depth.ndim != 2 or intrinsics.shape != (3, 3) or extrinsics.shape != (4, 4):
        raise ValueError(f"need depth (H, W), intrinsics (3, 3), extrinsics (4, 4); got {depth.shape}, "
                         f"{intrinsics.shape}, {extrinsics.shape}")
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    cam = np.stack([(u + 0.5 - intrinsics[0, 2]) * z / intrinsics[0, 0],
                    (v + 0.5 - intrinsics[1, 2]) * z / intrinsics[1, 1], z], axis=-1)
    return cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]


def segment_garment(rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray,
                    config: SegmentConfig = SegmentConfig(), table_plane: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool mask of the garment in a frame of a garment on a table (see the module).
    ``table_plane`` (4,) ``(a, b, c, d)``, unit normal up, is a calibrated table
    (``robot_worker.calibration``): used as it is instead of fitting one to the depth."""
    if rgb.shape != depth.shape + (3,):
        raise ValueError(f"rgb {rgb.shape} must be depth's {depth.shape} x 3")
    world = back_project_image(depth, intrinsics, extrinsics)  # (H, W, 3)
    valid = np.isfinite(world).all(axis=-1)
    if valid.sum() < 3:
        return np.zeros(depth.shape, bool)
    plane = fit_table_plane(world[valid], config) if table_plane is None else np.asarray(table_plane, dtype=float)
    height = world @ plane[:3] + plane[3]  # (H, W) signed distance to the table plane
    on_table = valid & (np.abs(height) < config.plane_threshold)
    table_colour = np.median(rgb[on_table].astype(np.float32), axis=0) if on_table.any() else np.zeros(3)
    colour_gap = np.linalg.norm(rgb.astype(np.float32) - table_colour, axis=-1)
    candidate = (valid & (height > config.min_height) & (height < config.max_height)
                 & (colour_gap > config.colour_threshold))
    return _largest_blob(world, candidate, config.cluster_eps)


def fit_table_plane(points: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """(4,) ``(a, b, c, d)`` of the dominant plane of world-frame points (M, 3) (open3d RANSAC on
    ``config.plane_sample`` of them), unit normal pointing up."""
    import open3d as o3d

    rng = np.random.default_rng(0)
    sample = points[rng.choice(len(points), min(len(points), config.plane_sample), replace=False)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample))
    plane, _inliers = cloud.segment_plane(config.plane_threshold, ransac_n=3, num_iterations=200)
    plane = np.asarray(plane, dtype=float) / float(np.linalg.norm(plane[:3]))
    # orient the normal upwards: what is off the table (the garment) lies above it; with nothing
    # off it (a bare, noiseless table) the world's +z decides
    height = sample @ plane[:3] + plane[3]
    above, below = int((height > config.plane_threshold).sum()), int((height < -config.plane_threshold).sum())
    if below > above or (below == above and plane[2] < 0):
        plane = -plane
    return plane


def _largest_blob(world: np.ndarray, candidate: np.ndarray, eps: float) -> np.ndarray:
    """``candidate`` reduced to the pixels of its largest spatial cluster (DBSCAN over 1 cm
    voxels, so the clustering costs the same however many pixels a garment covers)."""
    import open3d as o3d

    if not candidate.any():
        return candidate
    keys = np.floor(world[candidate] / 0.01).astype(np.int64)  # (M, 3)
    voxels, inverse = np.unique(keys, axis=0, return_inverse=True)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector((voxels + 0.5) * 0.01))
    labels = np.asarray(cloud.cluster_dbscan(eps=eps, min_points=3))
    if labels.max() < 0:
        return np.zeros_like(candidate)
    biggest = np.bincount(labels[labels >= 0]).argmax()
    mask = np.zeros_like(candidate)
    mask[candidate] = labels[inverse.reshape(-1)] == biggest
    return mask
