"""Parametric two-layer shirt templates: mesh, NOCS, semantic keypoints and the canonical flat pose.

A shirt is a flat outline (body rectangle, sloped shoulders, neck notch, two sleeves) sampled on
a square grid. The grid is laid twice, as a back layer and a front layer; boundary vertices on the
side, shoulder and sleeve seams are shared by both layers (sewn), while the hem, the neck and the
cuffs stay open. Everything is rebuilt from a flat dict of floats (``GarmentTemplate.params``), so
a ``Garment`` row in the database can store it.

Template frame: metres, x across the garment (negative x is the garment's right side when it lies
front up), y from the hem (0) up to the collar, z from the back layer (0) to the front layer.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from matplotlib.path import Path

from store.enums import GarmentCategory, Split

# Gap between the two layers when flat; also the cloth's collision thickness (see cloth.py).
LAYER_GAP = 0.006
# The grid spacing is chosen so that a shirt has about this many vertices (speed is per vertex).
TARGET_VERTICES = 1900
# Limits on the grid spacing (metres), whatever the garment's size.
MIN_SPACING, MAX_SPACING = 0.015, 0.035

# vertex layer codes
BACK, FRONT, SEAM = 0, 1, 2
# vertex part codes
BODY, SLEEVE = 0, 1

KEYPOINT_NAMES = (
    "right_shoulder",
    "left_shoulder",
    "right_cuff",
    "left_cuff",
    "right_hem",
    "left_hem",
    "collar",
)

# Sampling ranges (metres, degrees) per category: within the paper's 38x60 cm to 80x167 cm.
_RANGES: dict[GarmentCategory, dict[str, tuple[float, float]]] = {
    GarmentCategory.short_sleeve: {
        "body_width": (0.38, 0.60),
        "body_length": (0.55, 0.80),
        "sleeve_length": (0.14, 0.25),
        "sleeve_width": (0.16, 0.24),
        "cuff_width": (0.13, 0.20),
        "sleeve_angle_deg": (25.0, 35.0),
        "neck_width": (0.15, 0.20),
        "neck_depth": (0.06, 0.10),
        "shoulder_drop": (0.03, 0.05),
    },
    GarmentCategory.long_sleeve: {
        "body_width": (0.42, 0.62),
        "body_length": (0.60, 0.80),
        "sleeve_length": (0.48, 0.62),
        "sleeve_width": (0.17, 0.24),
        "cuff_width": (0.09, 0.13),
        "sleeve_angle_deg": (40.0, 50.0),
        "neck_width": (0.15, 0.20),
        "neck_depth": (0.06, 0.10),
        "shoulder_drop": (0.03, 0.05),
    },
}


@dataclass(frozen=True)
class GarmentTemplate:
    """A shirt's shape in metres (degrees for the sleeve angle below the horizontal).

    ``spacing`` is the grid step; 0 picks one that gives about ``TARGET_VERTICES`` vertices.
    """

    category: GarmentCategory
    body_width: float
    body_length: float
    sleeve_length: float
    sleeve_width: float
    cuff_width: float
    sleeve_angle_deg: float
    neck_width: float
    neck_depth: float
    shoulder_drop: float
    spacing: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "category", GarmentCategory(self.category))
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name != "category" and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"garment parameter {field.name} must be a finite number, got {value!r}")
        if min(self.body_width, self.body_length, self.sleeve_length, self.sleeve_width, self.cuff_width) <= 0:
            raise ValueError(f"garment sizes must be positive: {self.params}")
        if not 0 <= self.sleeve_angle_deg < 80:
            raise ValueError(f"sleeve_angle_deg must be in [0, 80), got {self.sleeve_angle_deg}")
        if self.neck_width >= self.body_width or self.neck_depth >= self.body_length / 2:
            raise ValueError(f"the neck must fit inside the body: {self.params}")
        if self.sleeve_width + self.shoulder_drop >= self.body_length:
            raise ValueError(f"the sleeve must be shorter than the body side: {self.params}")
        if self.spacing < 0:
            raise ValueError(f"spacing must be >= 0, got {self.spacing}")
        if self.spacing == 0:
            estimate = math.sqrt(2 * self.flat_area / TARGET_VERTICES)
            object.__setattr__(self, "spacing", float(np.clip(estimate, MIN_SPACING, MAX_SPACING)))

    # ---- serialisation -------------------------------------------------------------------
    @property
    def params(self) -> dict[str, float | str]:
        """Everything needed to rebuild the mesh exactly (category as its string value)."""
        out: dict[str, float | str] = {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)
                                       if f.name != "category"}
        out["category"] = self.category.value
        return out

    @classmethod
    def from_params(cls, params: dict) -> "GarmentTemplate":
        """Rebuild from ``params``; unknown or missing keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(params) - names
        missing = names - set(params) - {"spacing"}
        if unknown or missing:
            raise ValueError(f"bad garment params: unknown {sorted(unknown)}, missing {sorted(missing)}")
        values = {k: (v if k == "category" else float(v)) for k, v in params.items()}
        return cls(**values)

    # ---- outline -------------------------------------------------------------------------
    @cached_property
    def _sleeve_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Left sleeve root (top), its axis u (outwards, sloping down) and width direction w."""
        theta = math.radians(self.sleeve_angle_deg)
        root = np.array([self.body_width / 2, self.body_length - self.shoulder_drop])
        u = np.array([math.cos(theta), -math.sin(theta)])
        w = np.array([-math.sin(theta), -math.cos(theta)])
        return root, u, w

    @cached_property
    def outline(self) -> np.ndarray:
        """(P, 2) counter-clockwise polygon of the flat shirt in the template frame."""
        half_w, length = self.body_width / 2, self.body_length
        root, u, w = self._sleeve_frame
        cuff_top = root + self.sleeve_length * u
        cuff_bottom = cuff_top + self.cuff_width * w
        armpit = np.array([half_w, length - self.shoulder_drop - self.sleeve_width])
        right_half = [
            [half_w, 0.0], armpit, cuff_bottom, cuff_top, root,
            [self.neck_width / 2, length], [0.0, length - self.neck_depth],
        ]
        left = np.array(right_half[:-1], dtype=float)
        mirrored = left[::-1] * np.array([-1.0, 1.0])
        return np.vstack([left, [right_half[-1]], mirrored])

    @cached_property
    def flat_area(self) -> float:
        """Area of one layer of the flat shirt (m^2), from the outline (shoelace formula)."""
        x, y = self.outline[:, 0], self.outline[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    def keypoints_2d(self) -> dict[str, np.ndarray]:
        """Semantic keypoints in the template frame (x, y)."""
        root, u, w = self._sleeve_frame
        cuff = root + self.sleeve_length * u + 0.5 * self.cuff_width * w
        half_w = self.body_width / 2
        flip = np.array([-1.0, 1.0])
        return {
            "right_shoulder": root * flip, "left_shoulder": root,
            "right_cuff": cuff * flip, "left_cuff": cuff,
            "right_hem": np.array([-half_w, 0.0]), "left_hem": np.array([half_w, 0.0]),
            "collar": np.array([0.0, self.body_length - self.neck_depth]),
        }

    def mesh(self) -> "GarmentMesh":
        """Build the two-layer mesh (deterministic for the parameters)."""
        return _build_mesh(self)


@dataclass(frozen=True)
class GarmentMesh:
    """A shirt mesh with everything ground truth needs. V vertices, F triangles.

    ``rest_2d`` (V, 2) template xy; ``rest`` (V, 3) flat template positions (layer offset in z);
    ``faces`` (F, 3) int32; ``nocs`` (V, 3) float32 in [0, 1]^3; ``layer`` (V,) BACK/FRONT/SEAM;
    ``part`` (V,) BODY/SLEEVE; ``mirror`` (V,) index of the bilateral mirror vertex (x -> -x,
    front <-> back); ``keypoints`` name -> vertex index; ``canonical`` (V, 3) world-frame flat pose
    on the table (collar towards the robots at -y, centred on the table origin).
    """

    template: GarmentTemplate
    rest_2d: np.ndarray
    rest: np.ndarray
    faces: np.ndarray
    nocs: np.ndarray
    layer: np.ndarray
    part: np.ndarray
    mirror: np.ndarray
    keypoints: dict[str, int]
    canonical: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.rest)

    @property
    def area(self) -> float:
        return self.template.flat_area


def template_to_world(points_2d: np.ndarray, template: GarmentTemplate) -> np.ndarray:
    """(N, 2) template xy -> (N, 2) world xy of the canonical pose: turned 180 degrees about z (so
    the collar faces the robots at -y) and centred on the table origin."""
    if points_2d.ndim != 2 or points_2d.shape[1] != 2:
        raise ValueError(f"points_2d must be (N, 2), got {points_2d.shape}")
    ys = template.outline[:, 1]
    centre_y = 0.5 * (ys.min() + ys.max())
    return np.stack([-points_2d[:, 0], -(points_2d[:, 1] - centre_y)], axis=1)


def _build_mesh(t: GarmentTemplate) -> GarmentMesh:
    h = t.spacing
    path = Path(t.outline)
    half_extent = np.abs(t.outline[:, 0]).max()
    kx = int(math.floor(half_extent / h))
    ky = int(math.floor(t.outline[:, 1].max() / h))
    ii, jj = np.meshgrid(np.arange(-kx, kx + 1), np.arange(0, ky + 1), indexing="ij")
    grid = np.stack([ii * h, jj * h], axis=-1)  # (X, Y, 2)
    inside = path.contains_points(grid.reshape(-1, 2), radius=-1e-9).reshape(ii.shape)
    # a hair of tolerance (radius sign depends on orientation) so points on the outline count
    inside |= Path(t.outline[::-1]).contains_points(grid.reshape(-1, 2), radius=-1e-9).reshape(ii.shape)
    faces_ij = _triangulate(inside, kx)
    used = np.zeros_like(inside)
    for tri in faces_ij:
        for a, b in tri:
            used[a, b] = True
    index = -np.ones(inside.shape, dtype=np.int64)
    index[used] = np.arange(int(used.sum()))
    xy = grid[used]  # (n, 2)
    tri2d = np.array([[index[a, b] for a, b in tri] for tri in faces_ij], dtype=np.int64)

    sewn = _sewn_boundary(t, xy, tri2d)
    n = len(xy)
    # layer copies: back = 0..n-1, front = n..2n-1, then sewn vertices are merged into the back copy
    front_id = np.arange(n) + n
    front_id[sewn] = np.flatnonzero(sewn)
    keep = np.ones(2 * n, dtype=bool)
    keep[n + np.flatnonzero(sewn)] = False
    remap = -np.ones(2 * n, dtype=np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    back_faces = tri2d[:, ::-1]  # reversed winding: back normals face down
    front_faces = front_id[tri2d]
    faces = remap[np.vstack([back_faces, front_faces])].astype(np.int32)

    all_xy = np.vstack([xy, xy])[keep]
    layer = np.concatenate([np.full(n, BACK), np.full(n, FRONT)])[keep]
    layer[np.flatnonzero(sewn)] = SEAM  # merged back copies come first, keep their position
    z = np.where(layer == FRONT, LAYER_GAP, np.where(layer == SEAM, LAYER_GAP / 2, 0.0))
    rest = np.column_stack([all_xy, z])

    mins, maxs = t.outline.min(axis=0), t.outline.max(axis=0)
    nocs_xy = (all_xy - mins) / (maxs - mins)
    nocs_z = np.where(layer == FRONT, 1.0, np.where(layer == SEAM, 0.5, 0.0))
    nocs = np.column_stack([nocs_xy, nocs_z]).astype(np.float32)

    root, u, _ = t._sleeve_frame
    along = (np.column_stack([np.abs(all_xy[:, 0]), all_xy[:, 1]]) - root) @ u
    part = np.where((np.abs(all_xy[:, 0]) > t.body_width / 2 + 1e-9) & (along > 0), SLEEVE, BODY)

    mirror = _mirror_map(all_xy, layer, h)
    keypoints = _keypoint_vertices(t, all_xy, layer)
    canonical = np.column_stack([template_to_world(all_xy, t), z + LAYER_GAP / 2])
    return GarmentMesh(t, all_xy, rest, faces, nocs, layer.astype(np.int8), part.astype(np.int8),
                       mirror, keypoints, canonical)


def _triangulate(inside: np.ndarray, kx: int) -> list[tuple[tuple[int, int], ...]]:
    """Triangles over grid cells: two per full cell, one per cell with three corners inside.
    The diagonal flips at x = 0 so the mesh is mirror symmetric."""
    faces: list[tuple[tuple[int, int], ...]] = []
    nx, ny = inside.shape
    for a in range(nx - 1):
        for b in range(ny - 1):
            p00, p10, p11, p01 = (a, b), (a + 1, b), (a + 1, b + 1), (a, b + 1)
            corners = [c for c in (p00, p10, p11, p01) if inside[c]]
            if len(corners) == 4:
                if a - kx >= 0:
                    faces += [(p00, p10, p11), (p00, p11, p01)]
                else:
                    faces += [(p00, p10, p01), (p10, p11, p01)]
            elif len(corners) == 3:
                faces.append(tuple(corners))
    return faces


def _sewn_boundary(t: GarmentTemplate, xy: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n,) bool: boundary vertices on a seam (sides, shoulders, sleeves), not at the hem, neck
    or cuffs, which stay open."""
    edges = np.sort(np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = np.zeros(len(xy), dtype=bool)
    boundary[unique[counts == 1].ravel()] = True
    h = t.spacing
    root, u, _ = t._sleeve_frame
    folded = np.column_stack([np.abs(xy[:, 0]), xy[:, 1]])
    hem = xy[:, 1] < 0.5 * h
    neck = (xy[:, 1] > t.body_length - t.neck_depth - 0.5 * h) & (np.abs(xy[:, 0]) < t.neck_width / 2 + 0.5 * h)
    cuff = (folded[:, 0] > t.body_width / 2) & ((folded - root) @ u > t.sleeve_length - 0.75 * h)
    return boundary & ~hem & ~neck & ~cuff


def _mirror_map(xy: np.ndarray, layer: np.ndarray, h: float) -> np.ndarray:
    """Index of each vertex's bilateral mirror: x -> -x and front <-> back (seams stay seams)."""
    swapped = np.where(layer == FRONT, BACK, np.where(layer == BACK, FRONT, SEAM))
    key = {(int(round(x / h)), int(round(y / h)), int(l)): i for i, ((x, y), l) in enumerate(zip(xy, layer))}
    mirror = np.array([key[(int(round(-x / h)), int(round(y / h)), int(s))]
                       for (x, y), s in zip(xy, swapped)], dtype=np.int64)
    return mirror


def _keypoint_vertices(t: GarmentTemplate, xy: np.ndarray, layer: np.ndarray) -> dict[str, int]:
    """Nearest front-or-seam vertex to each keypoint (the side a camera sees when flat)."""
    visible = np.flatnonzero(layer != BACK)
    out = {}
    for name, point in t.keypoints_2d().items():
        out[name] = int(visible[np.argmin(np.linalg.norm(xy[visible] - point, axis=1))])
    return out


def sample_template(category: GarmentCategory | str, rng: np.random.Generator) -> GarmentTemplate:
    """One random shirt of ``category`` within the paper's size range."""
    ranges = _RANGES[GarmentCategory(category)]
    values = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in ranges.items()}
    return GarmentTemplate(category=GarmentCategory(category), **values)


def garment_set(category: GarmentCategory | str, split: Split | str, count: int, seed: int = 0
                ) -> list[GarmentTemplate]:
    """``count`` seeded garments of a split. Train and test draw from disjoint random streams, so
    the held-out test garments never coincide with training ones."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    stream = {Split.train: 0, Split.test: 1}[Split(split)]
    rng = np.random.default_rng([seed, stream, list(GarmentCategory).index(GarmentCategory(category))])
    return [sample_template(category, rng) for _ in range(count)]
