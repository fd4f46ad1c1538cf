"""An overhead pinhole RGB-D camera: numba z-buffer rasteriser and back-projection.

Depth is the camera-frame z of the nearest surface (as depth cameras report it), computed with
perspective-correct interpolation so it matches ray casting (open3d is the test oracle). The
table (z = 0) fills every pixel the garment does not cover.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole camera looking straight down from ``height`` metres above the table origin.

    Camera frame (OpenCV): x right, y down in the image, z along the view. The image's top
    edge faces +y of the world (away from the robots)."""

    width: int = 640
    height_px: int = 480
    focal: float = 525.0
    height: float = 1.8
    depth_noise: float = 0.0  # standard deviation (m) of Gaussian depth noise, 0 = none
    table_rgb: tuple[int, int, int] = (150, 130, 105)
    intrinsics: np.ndarray = field(init=False, repr=False)
    extrinsics: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        k = np.array([[self.focal, 0, self.width / 2], [0, self.focal, self.height_px / 2], [0, 0, 1]])
        # camera-to-world: camera x = world x, camera y = world -y, camera z = world -z
        t = np.eye(4)
        t[:3, :3] = np.diag([1.0, -1.0, -1.0])
        t[:3, 3] = [0.0, 0.0, self.height]
        object.__setattr__(self, "intrinsics", k)
        object.__setattr__(self, "extrinsics", t)


@dataclass(frozen=True)
class Render:
    """Per-pixel buffers of one frame: depth (H, W) float32 m, face (H, W) int32 triangle id
    (-1 for table) and bary (H, W, 3) float32 barycentric weights."""

    depth: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


def world_to_camera(points: np.ndarray, camera: Camera) -> np.ndarray:
    """(N, 3) world frame -> (N, 3) camera frame."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) world-frame xyz, got {points.shape}")
    rot, trans = camera.extrinsics[:3, :3], camera.extrinsics[:3, 3]
    return (points - trans) @ rot  # inverse of a rotation is its transpose


def render(vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> Render:
    """Rasterise a triangle mesh (vertices (V, 3) world frame, faces (F, 3))."""
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    cam = world_to_camera(np.asarray(vertices, dtype=np.float64), camera)
    depth = np.full((camera.height_px, camera.width), camera.height, dtype=np.float64)
    face = -np.ones((camera.height_px, camera.width), dtype=np.int32)
    bary = np.zeros((camera.height_px, camera.width, 3), dtype=np.float64)
    k = camera.intrinsics
    _rasterise(cam, faces.astype(np.int64), k[0, 0], k[1, 1], k[0, 2], k[1, 2], depth, face, bary)
    return Render(depth.astype(np.float32), face, bary.astype(np.float32))


@numba.njit(cache=True)
def _rasterise(cam, faces, fx, fy, cx, cy, depth, face_id, bary):
    """Z-buffer over pixel centres (u + 0.5, v + 0.5). Screen-space barycentrics are turned
    into perspective-correct ones by weighting with 1 / z."""
    h, w = depth.shape
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        z0, z1, z2 = cam[i0, 2], cam[i1, 2], cam[i2, 2]
        if z0 <= 1e-6 or z1 <= 1e-6 or z2 <= 1e-6:
            continue
        u0, v0 = fx * cam[i0, 0] / z0 + cx, fy * cam[i0, 1] / z0 + cy
        u1, v1 = fx * cam[i1, 0] / z1 + cx, fy * cam[i1, 1] / z1 + cy
        u2, v2 = fx * cam[i2, 0] / z2 + cx, fy * cam[i2, 1] / z2 + cy
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        if abs(area) < 1e-12:
            continue
        lo_u = max(int(np.floor(min(u0, u1, u2) - 0.5)), 0)
        hi_u = min(int(np.ceil(max(u0, u1, u2) - 0.5)), w - 1)
        lo_v = max(int(np.floor(min(v0, v1, v2) - 0.5)), 0)
        hi_v = min(int(np.ceil(max(v0, v1, v2) - 0.5)), h - 1)
        for py in range(lo_v, hi_v + 1):
            sy = py + 0.5
            for px in range(lo_u, hi_u + 1):
                sx = px + 0.5
                b0 = ((u1 - sx) * (v2 - sy) - (u2 - sx) * (v1 - sy)) / area
                b1 = ((u2 - sx) * (v0 - sy) - (u0 - sx) * (v2 - sy)) / area
                b2 = 1.0 - b0 - b1
                if b0 < 0.0 or b1 < 0.0 or b2 < 0.0:
                    continue
                q0, q1, q2 = b0 / z0, b1 / z1, b2 / z2
                inv_z = q0 + q1 + q2
                z = 1.0 / inv_z
                if z < depth[py, px]:
                    depth[py, px] = z
                    face_id[py, px] = f
                    bary[py, px, 0] = q0 * z
                    bary[py, px, 1] = q1 * z
                    bary[py, px, 2] = q2 * z


def back_project(depth: np.ndarray, mask: np.ndarray, camera: Camera) -> np.ndarray:
    """(M, 3) world-frame points of the masked pixels (row-major order) of a depth image."""
    if depth.shape != mask.shape or depth.shape != (camera.height_px, camera.width):
        raise ValueError(f"depth {depth.shape} and mask {mask.shape} must be the camera's image size")
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    k = camera.intrinsics
    cam = np.column_stack([(u + 0.5 - k[0, 2]) * z / k[0, 0], (v + 0.5 - k[1, 2]) * z / k[1, 1], z])
    rot, trans = camera.extrinsics[:3, :3], camera.extrinsics[:3, 3]
    return cam @ rot.T + trans


def vertex_colours(nocs: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """(V, 3) uint8 garment texture: front and back layers in different colours, with stripes
    across the body so flips and folds are visible in the RGB image."""
    stripes = (np.floor(nocs[:, 1] * 8) % 2).astype(bool)
    front = np.where(stripes[:, None], [40, 90, 200], [70, 140, 230])
    back = np.where(stripes[:, None], [200, 70, 60], [230, 120, 90])
    colours = np.where((layer == 0)[:, None], back, front)
    return colours.astype(np.uint8)


def shade(render_out: Render, faces: np.ndarray, colours: np.ndarray, camera: Camera) -> np.ndarray:
    """(H, W, 3) uint8 RGB: interpolated vertex colours, table colour elsewhere, darkened with
    height so layers and wrinkles read in the image."""
    rgb = np.empty(render_out.depth.shape + (3,), dtype=np.float32)
    rgb[:] = camera.table_rgb
    m = render_out.mask
    corners = faces[render_out.face[m]]  # (M, 3) vertex ids
    mixed = (colours[corners].astype(np.float32) * render_out.bary[m][:, :, None]).sum(axis=1)
    height = camera.height - render_out.depth[m]
    rgb[m] = mixed * np.clip(0.8 + 2.0 * height, 0.6, 1.2)[:, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)
