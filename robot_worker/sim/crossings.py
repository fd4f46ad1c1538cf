"""Where a garment passes through itself: mesh edges that cross a triangle of another part.

A cloth solver that lets a sheet through another leaves the garment knotted: the crossing
parts cannot separate again, and a fling lifts a tangle instead of a shirt. Crossings between an
edge and a triangle at most ``LOCAL_HOPS`` mesh edges apart (a crease folding over its next
triangles, the two layers beside a seam) are bending, not a knot, and are not counted. Nearness
is measured along the mesh, not in the flat template: the front layer and the back layer under it
share their template position but are far apart on the mesh (joined only at the seams), so one
layer pushed through the other counts. Used by the untangling pass (``untangle.py``), the
simulator's tests and its bench; the search walks a grid of edge boxes, about 13 ms a garment.
"""

from __future__ import annotations

import numba
import numpy as np

from robot_worker.sim.garment import GarmentMesh
from robot_worker.sim.geometry import adjacency, box_grid, cross, dot, meets_first_here, mesh_edges, sub, within_hops

LOCAL_HOPS = 3  # an edge through a triangle at most this many mesh edges away is a crease, not a knot


def count_crossings(positions: np.ndarray, mesh: GarmentMesh) -> int:
    """Number of (edge, triangle) pairs of ``positions`` (V, 3) where the edge passes through
    the triangle, unless the two lie within ``LOCAL_HOPS`` edges of each other on the mesh."""
    if positions.shape != mesh.rest.shape:
        raise ValueError(f"positions must be {mesh.rest.shape}, got {positions.shape}")
    faces = mesh.faces.astype(np.int64)
    edges, _ = mesh_edges(faces)
    adj_ptr, adj = adjacency(mesh.n_vertices, edges)
    cell = float(np.linalg.norm(mesh.rest[edges[:, 0]] - mesh.rest[edges[:, 1]], axis=1).max())
    return len(crossing_pairs(np.asarray(positions, dtype=np.float64), faces, edges, adj_ptr, adj, cell))


def crossing_pairs(x: np.ndarray, faces: np.ndarray, edges: np.ndarray, adj_ptr: np.ndarray, adj: np.ndarray,
                   cell: float, hops: int = LOCAL_HOPS) -> np.ndarray:
    """(P, 2) (edge index, face index) of each edge of ``x`` (V, 3) float64 that passes through a
    triangle more than ``hops`` mesh edges away from it (``adj_ptr``, ``adj``: the mesh's CSR
    neighbours; ``cell``: the grid step of the search, about the longest edge)."""
    pairs = np.zeros((len(edges) * 4, 2), dtype=np.int64)
    n = _edge_triangle_crossings(x, faces, edges, cell, pairs)
    local = within_hops(adj_ptr, adj, edges[pairs[:n, 0]], faces[pairs[:n, 1]], hops)
    return pairs[:n][~local]


@numba.njit(cache=True)
def _edge_triangle_crossings(x, faces, edges, cell, out):
    """Fill ``out`` with (edge, face) pairs whose segment passes through the triangle
    (Moller-Trumbore), skipping pairs that share a vertex; returns how many (capped). Each
    triangle's box visits the cells of a grid of edge boxes (``box_grid``); a pair is tested once,
    in the first cell both boxes share."""
    starts = np.empty((edges.shape[0], 3))
    spans = np.empty((edges.shape[0], 3))
    for e in range(edges.shape[0]):
        for axis in range(3):
            starts[e, axis] = x[edges[e, 0], axis]
            spans[e, axis] = x[edges[e, 1], axis] - x[edges[e, 0], axis]
    cell, origin, dims, box_min, box_max, lo, hi, start, entries = box_grid(starts, spans, 1.0, cell, 0)
    box_lo = np.empty(3, dtype=np.int64)
    box_hi = np.empty(3, dtype=np.int64)
    face_min = np.empty(3)
    face_max = np.empty(3)
    n = 0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        for axis in range(3):
            face_min[axis] = min(x[a, axis], x[b, axis], x[c, axis])
            face_max[axis] = max(x[a, axis], x[b, axis], x[c, axis])
            box_lo[axis] = max(int(np.floor(face_min[axis] / cell)) - origin[axis], 0)
            box_hi[axis] = min(int(np.floor(face_max[axis] / cell)) - origin[axis], dims[axis] - 1)
        for ix in range(box_lo[0], box_hi[0] + 1):
            for iy in range(box_lo[1], box_hi[1] + 1):
                for iz in range(box_lo[2], box_hi[2] + 1):
                    cell_index = (ix * dims[1] + iy) * dims[2] + iz
                    for k in range(start[cell_index], start[cell_index + 1]):
                        e = entries[k]
                        if not meets_first_here(ix, iy, iz, e, lo, box_min, box_max, box_lo, face_min, face_max):
                            continue
                        i, j = edges[e, 0], edges[e, 1]
                        if a == i or a == j or b == i or b == j or c == i or c == j:
                            continue
                        if segment_through_triangle(x, i, j, a, b, c) and n < out.shape[0]:
                            out[n, 0] = e
                            out[n, 1] = f
                            n += 1
    return n


@numba.njit(cache=True)
def segment_through_triangle(x, i, j, a, b, c):
    """Whether segment ij passes through the inside of triangle abc (Moller-Trumbore)."""
    d = sub(x, j, i)
    e1, e2 = sub(x, b, a), sub(x, c, a)
    pv = cross(d, e2)
    det = dot(e1, pv)
    if abs(det) < 1e-14:
        return False
    tv = sub(x, i, a)
    u = dot(tv, pv) / det
    if u < 0.0 or u > 1.0:
        return False
    q = cross(tv, e1)
    v = dot(d, q) / det
    if v < 0.0 or u + v > 1.0:
        return False
    t = dot(e2, q) / det
    return 0.0 < t < 1.0
