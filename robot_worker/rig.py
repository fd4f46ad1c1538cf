"""What a robot worker needs from a rig: the camera ``Frame`` it sees and the ``Rig`` it drives.

``policy.types.Observation`` is what UFONet is handed (a masked point cloud); a ``Frame`` is
everything the rig's camera gave, from which that observation and the logged sample are made.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One camera frame. Images are (H, W); points are the masked pixels back-projected to the
    world frame (metres, z up, table at z = 0). ``points_nocs`` and ``points_vertex`` are the
    ground-truth NOCS and mesh vertex of the surface seen at each point: a simulator knows them,
    a real rig does not (None)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres
    mask: np.ndarray  # (H, W) bool
    points_xyz: np.ndarray  # (N, 3) float32 world frame
    points_rgb: np.ndarray  # (N, 3) uint8
    points_nocs: np.ndarray | None  # (N, 3) float32
    points_vertex: np.ndarray | None  # (N,) int32
    intrinsics: np.ndarray  # (3, 3)
    extrinsics: np.ndarray  # (4, 4) camera-to-world
