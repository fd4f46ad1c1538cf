"""Undo the places where a garment has passed through itself, after the solver has run.

Why a pass of its own: the solver's contacts keep vertices off triangles, but an edge can still
slip through an edge, or a sheet through another pinched between a gripper and a pile, and once
through, the contacts hold it on the wrong side (``crossings.py``). Most of what is left after a
primitive is small (a vertex poked through the sheet it lies on counts once for each of its edges
through that sheet, about 6), and left in, it knots the next fling.

Two stages, each run in rounds while crossings are left:

1. Enclosed regions, after Baraff, Witkin & Kass, "Untangling cloth" (SIGGRAPH 2003): the edges
   that cross a triangle are where the intersection curve cuts the mesh, so with them taken out,
   the vertices the curve encloses come apart from the rest of the garment. They are on the wrong
   side: each is moved back through the triangle its edge crosses, to the side of that edge's
   other end, a layer gap clear of it; moving a region's rim brings the next ring to the curve.
2. What encloses no vertex (two edges linked like a chain's, a curve that runs off the cloth's
   edge at the hem or a cuff): for each crossing left, the few small moves that would undo it are
   tried, and the one that leaves the fewest crossings around the vertices it moves is kept if
   that is fewer than before. Every kept move lowers the garment's count, so the stage ends.

Vertices a gripper holds never move.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numba
import numpy as np

from robot_worker.sim.crossings import LOCAL_HOPS, crossing_pairs, segment_through_triangle
from robot_worker.sim.geometry import dot, sub, unit_normal, within_hops

MAX_ROUNDS = 8  # of each stage; a round takes one crossing search (about 13 ms)


def untangle(x: np.ndarray, faces: np.ndarray, edges: np.ndarray, adj_ptr: np.ndarray, adj: np.ndarray,
             cell: float, movable: np.ndarray, gap: float) -> np.ndarray:
    """Move vertices of ``x`` (V, 3, in place) until no edge passes through a triangle more than
    ``LOCAL_HOPS`` away, or no small move undoes one; moved vertices end ``gap`` clear of the
    sheet they crossed. ``movable`` (V,) bool: which may move (not the held ones). Returns (V,)
    bool: the vertices moved. A garment with no crossing costs one search."""
    moved = np.zeros(len(x), dtype=bool)
    pairs = crossing_pairs(x, faces, edges, adj_ptr, adj, cell)
    for _ in range(MAX_ROUNDS):
        if len(pairs) == 0 or not _move_enclosed_regions(x, faces, edges, pairs, movable, gap, moved):
            break
        pairs = crossing_pairs(x, faces, edges, adj_ptr, adj, cell)
    if len(pairs) == 0:
        return moved
    incidence = Incidence.of(len(x), faces, edges)
    beyond_repair: set[tuple[int, int]] = set()  # crossings no move undid: not tried again
    for _ in range(MAX_ROUNDS):
        repaired = False
        for e, f in pairs:
            if (e, f) in beyond_repair:
                continue
            if _repair(x, faces, edges, adj_ptr, adj, incidence, e, f, movable, gap, moved):
                repaired = True
            else:
                beyond_repair.add((e, f))
        if not repaired:
            break
        pairs = crossing_pairs(x, faces, edges, adj_ptr, adj, cell)
    return moved


def _move_enclosed_regions(x: np.ndarray, faces: np.ndarray, edges: np.ndarray, pairs: np.ndarray,
                           movable: np.ndarray, gap: float, moved: np.ndarray) -> bool:
    """Stage 1: the components of the mesh with the crossing edges cut; returns whether any
    enclosed vertex moved."""
    cut = np.zeros(len(edges), dtype=bool)
    cut[pairs[:, 0]] = True
    label = _components(len(x), edges, cut)
    size = np.bincount(label, minlength=len(x))
    return _move_enclosed(x, faces, edges, pairs, label, size, movable, gap, moved)


class Incidence(NamedTuple):
    """CSR lists of the edges and of the faces around each vertex."""

    edge_ptr: np.ndarray
    edge_ids: np.ndarray
    face_ptr: np.ndarray
    face_ids: np.ndarray

    @classmethod
    def of(cls, n: int, faces: np.ndarray, edges: np.ndarray) -> "Incidence":
        def csr(items: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            owner = items.ravel()
            ids = np.repeat(np.arange(len(items)), items.shape[1])
            order = np.argsort(owner, kind="stable")
            return np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=n))]), ids[order]

        return cls(*csr(edges), *csr(faces))


def _repair(x: np.ndarray, faces: np.ndarray, edges: np.ndarray, adj_ptr: np.ndarray, adj: np.ndarray,
            incidence: Incidence, e: int, f: int, movable: np.ndarray, gap: float, moved: np.ndarray) -> bool:
    """Try the few small moves that undo one crossing of edge ``e`` through face ``f`` (either end
    of the edge through the face, the face past the nearer end, or the edge and the face's nearest
    edge through each other: two edges linked like a chain's, which enclose no vertex) and make
    the one that leaves the fewest crossings around what it moves, if that is fewer than before:
    each kept move lowers the garment's count. Returns whether one was made."""
    i, j = edges[e]
    corners = faces[f]
    if not segment_through_triangle(x, i, j, *corners):
        return False  # an earlier repair undid it
    best, best_gain = None, 0
    for vertices, shift in _candidate_moves(x, i, j, corners, gap):
        if not movable[vertices].all():
            continue
        before = _crossings_touching(x, faces, edges, *incidence, vertices, adj_ptr, adj)
        x[vertices] += shift
        gain = before - _crossings_touching(x, faces, edges, *incidence, vertices, adj_ptr, adj)
        x[vertices] -= shift
        if gain > best_gain:
            best, best_gain = (vertices, shift), gain
    if best is None:
        return False
    x[best[0]] += best[1]
    moved[best[0]] = True
    return True


def _candidate_moves(x: np.ndarray, i: int, j: int, corners: np.ndarray,
                     gap: float) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(vertices, (k, 3) shifts) of each move that takes edge ij off face ``corners``."""
    a, b, c = x[corners]
    normal = np.cross(b - a, c - a)
    if np.linalg.norm(normal) < 1e-14:
        return
    normal /= np.linalg.norm(normal)
    side_i, side_j = (x[i] - a) @ normal, (x[j] - a) @ normal
    yield np.array([i]), ((np.sign(side_j) * gap - side_i) * normal)[None]
    yield np.array([j]), ((np.sign(side_i) * gap - side_j) * normal)[None]
    near = side_i if abs(side_i) < abs(side_j) else side_j
    yield corners, np.tile((near + np.sign(near) * gap) * normal, (3, 1))
    k, l, along = min(((k, l, _closest_between(x[i], x[j], x[k], x[l])) for k, l in
                       ((corners[0], corners[1]), (corners[1], corners[2]), (corners[2], corners[0]))),
                      key=lambda item: np.linalg.norm(item[2]))
    length = np.linalg.norm(along)
    if length > 1e-12:
        direction = along / length  # from the face's edge to edge ij
        half = 0.5 * (length + gap) * direction
        yield np.array([i, j, k, l]), np.array([-half, -half, half, half])


def _closest_between(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The shortest vector from segment rs to segment pq (Ericson 5.1.9, clamped)."""
    d1, d2, w = q - p, s - r, p - r
    a, e, b, c, f = d1 @ d1, d2 @ d2, d1 @ d2, d1 @ w, d2 @ w
    den = a * e - b * b
    t = np.clip((b * f - c * e) / den, 0.0, 1.0) if den > 1e-18 else 0.0
    u = np.clip((b * t + f) / e, 0.0, 1.0)
    t = np.clip((b * u - c) / a, 0.0, 1.0)
    return (p + t * d1) - (r + u * d2)


@numba.njit(cache=True)
def _components(n, edges, cut):
    """(n,) the connected component of each vertex over the edges not ``cut`` (union-find)."""
    parent = np.arange(n)
    for e in range(edges.shape[0]):
        if cut[e]:
            continue
        i, j = _root(parent, edges[e, 0]), _root(parent, edges[e, 1])
        if i != j:
            parent[max(i, j)] = min(i, j)
    for i in range(n):
        parent[i] = _root(parent, i)
    return parent


@numba.njit(cache=True, inline="always")
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@numba.njit(cache=True)
def _move_enclosed(x, faces, edges, pairs, label, size, movable, gap, moved):
    """For each crossing (edge, face) whose two ends lie in different components, move the end in
    the smaller one through the face's plane to the other end's side, ``gap`` past it. Returns
    whether any vertex moved."""
    any_moved = False
    for k in range(pairs.shape[0]):
        i, j = edges[pairs[k, 0], 0], edges[pairs[k, 0], 1]
        if label[i] == label[j]:
            continue  # the curve does not close on the mesh here
        if size[label[i]] > size[label[j]]:
            i, j = j, i  # i: the enclosed end
        if not movable[i]:
            continue
        a, b, c = faces[pairs[k, 1], 0], faces[pairs[k, 1], 1], faces[pairs[k, 1], 2]
        normal, ok = unit_normal(x, a, b, c)
        if not ok:
            continue
        side_i, side_j = dot(sub(x, i, a), normal), dot(sub(x, j, a), normal)
        if side_i * side_j >= 0.0:
            continue  # an earlier move this round already took it through
        step = (gap if side_j > 0.0 else -gap) - side_i
        for axis in range(3):
            x[i, axis] += step * normal[axis]
        moved[i] = True
        any_moved = True
    return any_moved


@numba.njit(cache=True)
def _crossings_touching(x, faces, edges, edge_ptr, edge_ids, face_ptr, face_ids, vertices, adj_ptr, adj):
    """How many (edge, face) crossings more than LOCAL_HOPS apart have an edge or a face at one
    of ``vertices``: all the crossings a move of those vertices can change. Only faces and edges
    that reach into the box around those vertices' edges and faces are tested."""
    edge_mine = np.zeros(edges.shape[0], dtype=np.bool_)
    face_mine = np.zeros(faces.shape[0], dtype=np.bool_)
    low = np.full(3, np.inf)
    high = np.full(3, -np.inf)
    for v in vertices:
        for k in range(edge_ptr[v], edge_ptr[v + 1]):
            edge_mine[edge_ids[k]] = True
        for k in range(face_ptr[v], face_ptr[v + 1]):
            face_mine[face_ids[k]] = True
            for corner in faces[face_ids[k]]:
                for axis in range(3):
                    low[axis] = min(low[axis], x[corner, axis])
                    high[axis] = max(high[axis], x[corner, axis])
    mine_edges = np.flatnonzero(edge_mine)
    mine_faces = np.flatnonzero(face_mine)
    count = 0
    for f in range(faces.shape[0]):
        if _reaches(x, faces[f], low, high):
            for e in mine_edges:
                count += _far_crossing(x, faces, edges, e, f, adj_ptr, adj)
    for e in range(edges.shape[0]):
        if not edge_mine[e] and _reaches(x, edges[e], low, high):
            for f in mine_faces:
                count += _far_crossing(x, faces, edges, e, f, adj_ptr, adj)
    return count


@numba.njit(cache=True, inline="always")
def _reaches(x, corners, low, high):
    """Whether the box of the vertices ``corners`` overlaps the box ``low``-``high``."""
    for axis in range(3):
        lo, hi = np.inf, -np.inf
        for v in corners:
            lo, hi = min(lo, x[v, axis]), max(hi, x[v, axis])
        if hi < low[axis] or lo > high[axis]:
            return False
    return True


@numba.njit(cache=True)
def _far_crossing(x, faces, edges, e, f, adj_ptr, adj):
    """1 when edge e passes through face f and the two are more than LOCAL_HOPS apart, else 0."""
    i, j = edges[e, 0], edges[e, 1]
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    for axis in range(3):  # boxes apart: the cheap test first
        if max(x[i, axis], x[j, axis]) < min(x[a, axis], x[b, axis], x[c, axis]):
            return 0
        if min(x[i, axis], x[j, axis]) > max(x[a, axis], x[b, axis], x[c, axis]):
            return 0
    if a == i or a == j or b == i or b == j or c == i or c == j:
        return 0
    if not segment_through_triangle(x, i, j, a, b, c):
        return 0
    return 0 if within_hops(adj_ptr, adj, edges[e:e + 1], faces[f:f + 1], LOCAL_HOPS)[0] else 1
