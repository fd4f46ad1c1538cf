"""Where a garment passes through itself: mesh edges that cross a triangle of another part.

A cloth solver that lets a sheet through another leaves the garment knotted: the crossing
parts cannot separate again, and a fling lifts a tangle instead of a shirt. Crossings within a
few grid cells of each other on the flat garment (a crease folding over its next triangles, the
two layers beside a seam) are bending, not a knot, and are not counted. Used by the simulator's tests and its bench.
"""

from __future__ import annotations

import numba
import numpy as np

from robot_worker.sim.cloth import _constraint_pairs, _cross, _dot, _sub
from robot_worker.sim.garment import GarmentMesh

LOCAL_CELLS = 3  # crossings whose edge and triangle lie nearer than this many grid cells at rest are local


def count_crossings(positions: np.ndarray, mesh: GarmentMesh) -> int:
    """Number of (edge, triangle) pairs of ``positions`` (V, 3) where the edge passes through
    the triangle, unless the two lie within ``LOCAL_CELLS`` grid cells of each other at rest."""
    if positions.shape != mesh.rest.shape:
        raise ValueError(f"positions must be {mesh.rest.shape}, got {positions.shape}")
    faces = mesh.faces.astype(np.int64)
    edges, _ = _constraint_pairs(faces)
    pairs = np.zeros((len(edges) * 4, 2), dtype=np.int64)
    n = _edge_triangle_crossings(np.asarray(positions, dtype=np.float64), faces, edges, pairs)
    edge_vertices, face_vertices = edges[pairs[:n, 0]], faces[pairs[:n, 1]]
    rest = mesh.rest_2d
    apart = np.linalg.norm(rest[edge_vertices][:, :, None] - rest[face_vertices][:, None], axis=3).min(axis=(1, 2))
    return int((apart >= LOCAL_CELLS * mesh.template.spacing).sum())


@numba.njit(cache=True)
def _edge_triangle_crossings(x, faces, edges, out):
    """Fill ``out`` with (edge, face) pairs whose segment passes through the triangle
    (Moller-Trumbore), skipping pairs that share a vertex; returns how many (capped)."""
    n = 0
    for e in range(edges.shape[0]):
        i, j = edges[e, 0], edges[e, 1]
        d = _sub(x, j, i)
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            if a == i or a == j or b == i or b == j or c == i or c == j:
                continue
            e1, e2 = _sub(x, b, a), _sub(x, c, a)
            pv = _cross(d, e2)
            det = _dot(e1, pv)
            if abs(det) < 1e-14:
                continue
            tv = _sub(x, i, a)
            u = _dot(tv, pv) / det
            if u < 0.0 or u > 1.0:
                continue
            q = _cross(tv, e1)
            v = _dot(d, q) / det
            if v < 0.0 or u + v > 1.0:
                continue
            t = _dot(e2, q) / det
            if 0.0 < t < 1.0 and n < out.shape[0]:
                out[n, 0] = e
                out[n, 1] = f
                n += 1
    return n
