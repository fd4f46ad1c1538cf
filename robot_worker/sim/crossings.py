"""Where a garment passes through itself: mesh edges that cross a triangle of another part.

A cloth solver that lets a sheet through another leaves the garment knotted: the crossing
parts cannot separate again, and a fling lifts a tangle instead of a shirt. Crossings between an
edge and a triangle at most ``LOCAL_HOPS`` mesh edges apart (a crease folding over its next
triangles, the two layers beside a seam) are bending, not a knot, and are not counted. Nearness
is measured along the mesh, not in the flat template: the front layer and the back layer under it
share their template position but are far apart on the mesh (joined only at the seams), so one
layer pushed through the other counts. Used by the simulator's tests and its bench.
"""

from __future__ import annotations

import numba
import numpy as np

from robot_worker.sim.garment import GarmentMesh
from robot_worker.sim.geometry import adjacency, cross, dot, mesh_edges, sub, within_hops

LOCAL_HOPS = 3  # an edge through a triangle at most this many mesh edges away is a crease, not a knot


def count_crossings(positions: np.ndarray, mesh: GarmentMesh) -> int:
    """Number of (edge, triangle) pairs of ``positions`` (V, 3) where the edge passes through
    the triangle, unless the two lie within ``LOCAL_HOPS`` edges of each other on the mesh."""
    if positions.shape != mesh.rest.shape:
        raise ValueError(f"positions must be {mesh.rest.shape}, got {positions.shape}")
    faces = mesh.faces.astype(np.int64)
    edges, _ = mesh_edges(faces)
    pairs = np.zeros((len(edges) * 4, 2), dtype=np.int64)
    n = _edge_triangle_crossings(np.asarray(positions, dtype=np.float64), faces, edges, pairs)
    adj_ptr, adj = adjacency(mesh.n_vertices, edges)
    local = within_hops(adj_ptr, adj, edges[pairs[:n, 0]], faces[pairs[:n, 1]], LOCAL_HOPS)
    return int((~local).sum())


@numba.njit(cache=True)
def _edge_triangle_crossings(x, faces, edges, out):
    """Fill ``out`` with (edge, face) pairs whose segment passes through the triangle
    (Moller-Trumbore), skipping pairs that share a vertex; returns how many (capped)."""
    n = 0
    for e in range(edges.shape[0]):
        i, j = edges[e, 0], edges[e, 1]
        d = sub(x, j, i)
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            if a == i or a == j or b == i or b == j or c == i or c == j:
                continue
            e1, e2 = sub(x, b, a), sub(x, c, a)
            pv = cross(d, e2)
            det = dot(e1, pv)
            if abs(det) < 1e-14:
                continue
            tv = sub(x, i, a)
            u = dot(tv, pv) / det
            if u < 0.0 or u > 1.0:
                continue
            q = cross(tv, e1)
            v = dot(d, q) / det
            if v < 0.0 or u + v > 1.0:
                continue
            t = dot(e2, q) / det
            if 0.0 < t < 1.0 and n < out.shape[0]:
                out[n, 0] = e
                out[n, 1] = f
                n += 1
    return n
