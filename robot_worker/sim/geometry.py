"""Mesh topology, the grid of boxes that finds what is near, and 3-vector helpers, shared by the
cloth solver, the crossing counter and the untangling pass.

Kept apart from ``cloth.py`` so a module that measures the cloth (``crossings.py``) needs none of
the solver's private names. The vector helpers are numba functions inlined into the kernels that
call them, so they cost nothing over writing the arithmetic out.
"""

from __future__ import annotations

import numba
import numpy as np


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique mesh edges (E, 2) and bending pairs (B, 2): the two vertices opposite each interior
    edge (a distance constraint across the hinge resists folding)."""
    half = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(half, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opposite = key[order], opposite[order]
    edges = np.unique(key, axis=0)
    same = np.all(key[1:] == key[:-1], axis=1)
    bends = np.column_stack([opposite[:-1][same], opposite[1:][same]])
    return edges.astype(np.int64), bends.astype(np.int64)


def adjacency(n: int, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR vertex neighbours: ``adj[ptr[i]:ptr[i+1]]`` are the neighbours of vertex i."""
    both = np.vstack([edges, edges[:, ::-1]])
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, both[:, 0] + 1, 1)
    return np.cumsum(ptr), both[:, 1].copy()


@numba.njit(cache=True)
def within_hops(adj_ptr, adj, sources, targets, hops):
    """(P,) bool: whether, for row k, some vertex of ``targets[k]`` is at most ``hops`` mesh edges
    from some vertex of ``sources[k]`` (breadth first from the sources, ``hops`` rings deep).
    Distance along the mesh, not in the flat template, tells the two layers apart: a point of the
    front layer and the back-layer point under it are neighbours only through a seam."""
    n = adj_ptr.shape[0] - 1
    seen = np.full(n, -1, dtype=np.int64)  # the row that last reached each vertex
    out = np.zeros(sources.shape[0], dtype=np.bool_)
    frontier = np.empty(n, dtype=np.int64)
    following = np.empty(n, dtype=np.int64)
    for k in range(sources.shape[0]):
        size = 0
        for s in sources[k]:
            if seen[s] != k:
                seen[s] = k
                frontier[size] = s
                size += 1
        for _ in range(hops):
            grown = 0
            for f in range(size):
                i = frontier[f]
                for e in range(adj_ptr[i], adj_ptr[i + 1]):
                    j = adj[e]
                    if seen[j] != k:
                        seen[j] = k
                        following[grown] = j
                        grown += 1
            frontier[:grown] = following[:grown]
            size = grown
        for t in targets[k]:
            if seen[t] == k:
                out[k] = True
    return out


MAX_GRID_CELLS_PER_BOX = 64  # boxes spread wider than this grid allows get coarser cells


@numba.njit(cache=True)
def box_grid(p, vel, horizon, cell, pad):
    """A dense grid over swept boxes, from each row of ``p`` to ``p + vel * horizon`` (a vertex
    over its motion, or an edge from one end to the other), ``pad`` cells wider on every side.
    Returns (cell, origin, dims, box_min, box_max, lo, hi, start, entries): the boxes in metres
    and in cells from ``origin``; each box is listed in every cell it covers,
    ``entries[start[c]:start[c + 1]]`` for cell c. Cells double until the grid has at most
    MAX_GRID_CELLS_PER_BOX cells a box (an exploded or widely spread garment)."""
    n = p.shape[0]
    box_min = np.empty((n, 3))
    box_max = np.empty((n, 3))
    for i in range(n):
        for axis in range(3):
            a, b = p[i, axis], p[i, axis] + vel[i, axis] * horizon
            box_min[i, axis], box_max[i, axis] = min(a, b), max(a, b)
    low = np.array([box_min[:, axis].min() for axis in range(3)])
    high = np.array([box_max[:, axis].max() for axis in range(3)])
    while True:
        origin = np.floor(low / cell).astype(np.int64) - pad
        dims = np.floor(high / cell).astype(np.int64) + pad - origin + 1
        if dims[0] * dims[1] * dims[2] <= MAX_GRID_CELLS_PER_BOX * n:
            break
        cell *= 2.0
    lo = np.empty((n, 3), dtype=np.int64)
    hi = np.empty((n, 3), dtype=np.int64)
    for i in range(n):
        for axis in range(3):
            lo[i, axis] = int(np.floor(box_min[i, axis] / cell)) - origin[axis]
            hi[i, axis] = int(np.floor(box_max[i, axis] / cell)) - origin[axis]
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        for ix in range(lo[i, 0], hi[i, 0] + 1):
            for iy in range(lo[i, 1], hi[i, 1] + 1):
                for iz in range(lo[i, 2], hi[i, 2] + 1):
                    start[(ix * dims[1] + iy) * dims[2] + iz + 1] += 1
    for k in range(start.shape[0] - 1):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    entries = np.empty(start[-1], dtype=np.int64)
    for i in range(n):
        for ix in range(lo[i, 0], hi[i, 0] + 1):
            for iy in range(lo[i, 1], hi[i, 1] + 1):
                for iz in range(lo[i, 2], hi[i, 2] + 1):
                    c = (ix * dims[1] + iy) * dims[2] + iz
                    entries[fill[c]] = i
                    fill[c] += 1
    return cell, origin, dims, box_min, box_max, lo, hi, start, entries


@numba.njit(cache=True, inline="always")
def meets_first_here(ix, iy, iz, k, lo, box_min, box_max, query_lo, query_min, query_max):
    """Whether box ``k`` of a ``box_grid``, listed in cell (ix, iy, iz), is to be tested against a
    query box (its lowest cell ``query_lo``, its extent ``query_min``-``query_max``) that visits
    that cell: the cell is the first the two share, so a pair is tested once, and the boxes
    themselves overlap, not just their cells."""
    if ix != max(lo[k, 0], query_lo[0]) or iy != max(lo[k, 1], query_lo[1]) or iz != max(lo[k, 2], query_lo[2]):
        return False
    for axis in range(3):
        if box_min[k, axis] > query_max[axis] or box_max[k, axis] < query_min[axis]:
            return False
    return True


@numba.njit(cache=True, inline="always")
def sub(p, i, j):
    """Row i minus row j of ``p`` (N, 3), as a tuple."""
    return (p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2])


@numba.njit(cache=True, inline="always")
def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True, inline="always")
def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@numba.njit(cache=True)
def unit_normal(p, a, b, c):
    """Unit normal of triangle abc and whether it is well defined."""
    n = cross(sub(p, b, a), sub(p, c, a))
    norm = np.sqrt(dot(n, n))
    if norm < 1e-14:
        return (0.0, 0.0, 0.0), False
    return (n[0] / norm, n[1] / norm, n[2] / norm), True
