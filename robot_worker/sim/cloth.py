"""A small XPBD cloth solver compiled with numba.

Why our own: packaged simulators were too slow or unstable on a 2-core CPU, or remeshed the
garment and lost vertex identity (see issue 3). This one keeps the template's vertices.

Each frame runs ``substeps`` small XPBD steps ("small steps" XPBD: one Gauss-Seidel pass per
substep, which is stiffer per unit of work than many iterations of one big step):
predict -> kinematic pins -> stretch and bending distance constraints -> vertex-triangle
self-collision with friction -> table contact with Coulomb friction -> velocities.

Self-collision keeps sheets from passing through each other, which matters more than it looks:
a shirt whose sleeve went through its body once stays knotted, hangs from the grippers as a
lump and lands as one, so no fling can open it (see ``crossings.py``). Contacts are found
through a grid of swept boxes (each vertex moved along its motion over the last frame), on all
cores, once a frame at rest and up to every ``collide_every`` substeps when the garment moves more
than a thickness a frame (a fling, a drop), so no pair closes unseen. Each contact pushes its
vertex back to the side of the triangle it was on when the pair came near, and that side is
remembered while the pair stays near: a vertex pushed through a sheet in one substep is pulled
back rather than held on the wrong side. Crossings can still happen (edge against edge, more
contacts than fit, a vertex beside an edge, a layer falling faster than a substep's contacts stop
it: the initial crumple runs with finer substeps for that), so the bench counts them, and
``untangle`` (``untangle.py``) undoes what is left once the cloth has come to rest. Grasps are
kinematic pins (inverse mass 0) that follow a gripper position. Everything is deterministic for
the same inputs.

World frame: metres, z up, table plane at z = 0.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import NamedTuple

import numba
import numpy as np

from robot_worker.sim.garment import LAYER_GAP, GarmentMesh
from robot_worker.sim.geometry import adjacency, box_grid, cross, dot, meets_first_here, mesh_edges, sub, unit_normal
from robot_worker.sim.untangle import untangle

# the contact search runs on all cores; OpenMP first, as it is thread-safe and ships with numba's
# wheels (an older TBB that another package brings would only be refused with a warning)
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
# OpenMP threads waiting for the next search sleep instead of spinning, unless the user chose:
# FoldLoop's processes share the machine (worker, annotator rollouts, learner), and with two
# simulating processes on two cores, spinning threads took each other's cores: a fling took 21-24 s
# instead of 5.0-6.5 s. Alone, sleeping costs 5-10 % (a mean of 4.0-4.2 s a fling against
# 3.7-3.9 s over four flings, twice each). libgomp reads it when it loads, at the first parallel
# search, so it is set here, before that.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

GRAVITY = -9.81


@dataclass(frozen=True)
class ClothConfig:
    """Solver settings. Defaults were tuned for ~2 cm grids of cotton-like shirts."""

    frame_dt: float = 1.0 / 60.0
    substeps: int = 12
    # XPBD compliance (inverse stiffness, m/N). Stretch gives a little (~330 N/m an edge, stiff
    # as cotton): an inextensible shirt lying flat cannot fit both layers a thickness apart
    # between seams that lie on the table, and Gauss-Seidel fighting that set flat shirts
    # trembling until they threw their sleeves about (6 of 8 flat shirts; some still at 24 substeps)
    stretch_compliance: float = 3e-3
    bend_compliance: float = 3.0  # stiffer bending springs short sleeves folded onto the body back open
    # collision thickness between cloth sheets and the radius of a vertex on the table
    thickness: float = LAYER_GAP
    friction: float = 0.6  # Coulomb, of cloth on the table and on cloth
    # linear velocity damping (1/s) and air drag along the surface normal (1/m)
    damping: float = 0.4
    air_drag: float = 2.0
    density: float = 0.2  # kg/m^2 of one layer
    collide_every: int = 3  # fewest substeps between self-collision searches (when fast; once a frame at rest)
    max_contacts_per_vertex: int = 8
    max_contact_speed: float = 0.3  # m/s a self-contact may push a vertex apart
    # share of touching layers' approach along the normal removed per substep; 1.0 knots flung
    # shirts less but shoves the collar half 2-7 cm when a fold lays cloth onto it (fold2 fails)
    contact_damping: float = 0.3
    # substeps while the initial state is made (``Cloth.substepping``): the crumple drops a shirt
    # from up to a metre onto itself, and a layer falling at 3 m/s crosses the layer gap in under
    # two of the default substeps, faster than the contacts stop it (bench/sim_speed.py, seeds
    # 0-4, median crossings after the crumple: 57 / 105 at 12 substeps, 6 / 30 at 36, short /
    # long sleeve). Seeds 0-9 with the counter that sees a layer through the other: 4 / 23 at 36,
    # 0 / 3 at 72 (long sleeves 14.5 at 54), for a few seconds more a reset. Primitives keep
    # ``substeps`` but for their landings (``landing_substeps``).
    crumple_substeps: int = 72
    # substeps while cloth lands on itself: a fling's lowering and every settle after a release.
    # A fling's crossings are made there (the hanging shirt has none: lifting it undoes a
    # crumple's); shoulder flings of 8 long sleeves, median crossings after: 9 at 12, 0 at 24,
    # 0 at 36, for 1.97 / 2.29 / 2.50 s a fling on a quiet machine
    landing_substeps: int = 24


class Contacts(NamedTuple):
    """Vertex-triangle pairs near each other, kept from one search to the next so a pair's side
    is remembered. The first ``count[0]`` are sorted by face, then vertex, so a pair is found
    again by binary search on face * V + vertex. The kernels fill the arrays in place."""

    vertex: np.ndarray  # (C,) int64
    face: np.ndarray  # (C,) int64
    bary: np.ndarray  # (C, 3) weights of the closest point on the face
    side: np.ndarray  # (C,) +1 or -1: which side of the face's normal the vertex belongs on
    count: np.ndarray  # (1,) int64

    @classmethod
    def empty(cls, capacity: int) -> "Contacts":
        return cls(np.zeros(capacity, np.int64), np.zeros(capacity, np.int64), np.zeros((capacity, 3)),
                   np.zeros(capacity), np.zeros(1, np.int64))


# The kernels take their inputs as these few named tuples (numba compiles them as typed
# structures), grouped by how long they live: the mesh's constraints for the garment's life, the
# solver settings per cloth, the grasp and the moving state per frame.


class Topology(NamedTuple):
    """The mesh and its constraints, fixed for a garment."""

    faces: np.ndarray  # (F, 3) int64
    edges: np.ndarray  # (E, 2) int64 stretch constraints
    edge_rest: np.ndarray  # (E,) rest lengths
    bends: np.ndarray  # (B, 2) int64 vertices across each interior edge
    bend_rest: np.ndarray  # (B,) rest distances
    adj_ptr: np.ndarray  # (V + 1,) CSR neighbours, see geometry.adjacency
    adj: np.ndarray
    cell: float  # contact grid cell (m): the longest edge


class Solver(NamedTuple):
    """``ClothConfig``'s settings that one frame needs."""

    frame_dt: float
    substeps: int
    stretch_compliance: float
    bend_compliance: float
    thickness: float
    friction: float
    damping: float
    air_drag: float
    max_contact_speed: float
    contact_damping: float


class Grasp(NamedTuple):
    """What the grippers hold this frame and where they move (linearly over the substeps)."""

    pin_vertex: np.ndarray  # (P,) int64 pinned vertices
    pin_gripper: np.ndarray  # (P,) int64 the gripper holding each
    pin_offset: np.ndarray  # (P, 3) from the gripper to the vertex
    anchors: np.ndarray  # (K,) int64 one grasped vertex per gripper
    tether: np.ndarray  # (K, V) rest geodesic distances from the anchors
    grip_from: np.ndarray  # (G, 3) gripper positions at the frame's start
    grip_to: np.ndarray  # (G, 3) and at its end


class State(NamedTuple):
    """The moving cloth: positions and velocities are advanced in place."""

    x: np.ndarray  # (V, 3)
    v: np.ndarray  # (V, 3)
    inv_mass: np.ndarray  # (V,) 0 where pinned
    motion: np.ndarray  # (V, 3) velocity over the last frame: it sweeps the contact search


class Cloth:
    """Positions and velocities of a garment mesh plus the constraints that move them.

    ``x`` and ``v`` are (V, 3) float64 in the world frame. Grippers are given as positions
    (G, 3); ``pin(vertices, gripper)`` attaches vertices rigidly to a gripper."""

    def __init__(self, mesh: GarmentMesh, config: ClothConfig | None = None) -> None:
        self.mesh = mesh
        self.config = config or ClothConfig()
        faces = mesh.faces.astype(np.int64)
        self.x = mesh.canonical.astype(np.float64).copy()
        self.v = np.zeros_like(self.x)
        edges, bends = mesh_edges(faces)
        rest_3d = mesh.rest.astype(np.float64)
        # rest lengths from the flat template: the garment's bending rest state is flat
        edge_rest = np.linalg.norm(rest_3d[edges[:, 0]] - rest_3d[edges[:, 1]], axis=1)
        bend_rest = np.linalg.norm(rest_3d[bends[:, 0]] - rest_3d[bends[:, 1]], axis=1)
        adj_ptr, adj = adjacency(len(self.x), edges)
        self.topology = Topology(faces, edges, edge_rest, bends, bend_rest, adj_ptr, adj, float(edge_rest.max()))
        vertex_mass = self.config.density * 2 * mesh.area / len(self.x)
        self.base_inv_mass = np.full(len(self.x), 1.0 / vertex_mass)
        self.pin_vertex = np.zeros(0, dtype=np.int64)
        self.pin_gripper = np.zeros(0, dtype=np.int64)
        self.pin_offset = np.zeros((0, 3))
        self.anchors = np.zeros(0, dtype=np.int64)  # one grasped vertex per gripper
        self.tether = np.zeros((0, len(self.x)))  # (K, V) rest geodesic distances from anchors
        self.grippers = np.zeros((2, 3))
        self.sim_time = 0.0
        self.contacts = Contacts.empty(self.config.max_contacts_per_vertex * len(self.x))
        self.last_x = self.x.copy()  # positions a frame ago: their motion sizes the contact search

    # ---- state -------------------------------------------------------------------------
    def set_state(self, x: np.ndarray, v: np.ndarray | None = None) -> None:
        """Replace positions (V, 3) world frame (and velocities, zero if None); drops pins."""
        if x.shape != self.x.shape:
            raise ValueError(f"positions must be {self.x.shape}, got {x.shape}")
        self.x = np.asarray(x, dtype=np.float64).copy()
        self.v = np.zeros_like(self.x) if v is None else np.asarray(v, dtype=np.float64).copy()
        self.contacts = Contacts.empty(len(self.contacts.vertex))  # sides are read afresh from x
        self.last_x = self.x.copy()
        self.release()

    def pin(self, vertices: np.ndarray, gripper: int, gripper_position: np.ndarray) -> None:
        """Attach ``vertices`` rigidly to gripper ``gripper`` placed at ``gripper_position`` (3,)."""
        vertices = np.asarray(vertices, dtype=np.int64)
        self.grippers[gripper] = gripper_position
        self.pin_vertex = np.concatenate([self.pin_vertex, vertices])
        self.pin_gripper = np.concatenate([self.pin_gripper, np.full(len(vertices), gripper)])
        self.pin_offset = np.vstack([self.pin_offset, self.x[vertices] - gripper_position])
        anchor = vertices[np.argmin(np.linalg.norm(self.x[vertices] - gripper_position, axis=1))]
        self.anchors = np.append(self.anchors, anchor)
        self.tether = np.vstack([self.tether, self.geodesic(anchor)[None]])

    def geodesic(self, vertex: int) -> np.ndarray:
        """(V,) rest distances along the garment (over mesh edges of the flat template) from
        ``vertex``: how far apart two points can be pulled before the cloth between them tears."""
        return _geodesic(self.topology.adj_ptr, self.topology.adj, self.mesh.rest, vertex)

    def release(self, gripper: int | None = None) -> None:
        """Let go of one gripper's vertices, or of all of them."""
        keep = np.zeros(len(self.pin_vertex), dtype=bool) if gripper is None else self.pin_gripper != gripper
        anchor_gripper = np.array([self.pin_gripper[self.pin_vertex == a][0] for a in self.anchors], dtype=np.int64)
        keep_anchor = np.zeros(len(self.anchors), dtype=bool) if gripper is None else anchor_gripper != gripper
        self.pin_vertex, self.pin_gripper, self.pin_offset = (
            self.pin_vertex[keep], self.pin_gripper[keep], self.pin_offset[keep])
        self.anchors, self.tether = self.anchors[keep_anchor], self.tether[keep_anchor]

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) mesh edges (the stretch constraints)."""
        return self.topology.edges

    @property
    def inv_mass(self) -> np.ndarray:
        inv = self.base_inv_mass.copy()
        inv[self.pin_vertex] = 0.0
        return inv

    # ---- stepping ------------------------------------------------------------------------
    @contextmanager
    def substepping(self, substeps: int) -> Iterator[None]:
        """Step with at least ``substeps`` a frame inside the block (same frame length), then as
        before: a landing inside the crumple keeps the crumple's finer steps."""
        config = self.config
        self.config = replace(config, substeps=max(config.substeps, substeps))
        try:
            yield
        finally:
            self.config = config

    def step(self, grippers_next: np.ndarray | None = None) -> None:
        """Advance one frame; pinned vertices move linearly from the current gripper positions
        to ``grippers_next`` (G, 3) across the substeps."""
        c = self.config
        target = self.grippers if grippers_next is None else np.asarray(grippers_next, dtype=np.float64)
        # the motion over the last frame, not the substep velocity: trembling in a pile moves a
        # vertex back and forth fast but takes it nowhere a contact could be missed
        motion = (self.x - self.last_x) / c.frame_dt
        travel = float(np.percentile(np.linalg.norm(motion, axis=1), 99)) * c.frame_dt
        searches = int(np.clip(np.ceil(travel / c.thickness), 1, max(c.substeps // c.collide_every, 1)))
        self.last_x = self.x.copy()
        solver = Solver(c.frame_dt, c.substeps, c.stretch_compliance, c.bend_compliance, c.thickness, c.friction,
                        c.damping, c.air_drag, c.max_contact_speed, c.contact_damping)
        grasp = Grasp(self.pin_vertex, self.pin_gripper, self.pin_offset, self.anchors, self.tether,
                      self.grippers.copy(), target.copy())
        _frame(State(self.x, self.v, self.inv_mass, motion), self.topology, solver, grasp, self.contacts, searches)
        self.grippers = target.copy()
        self.sim_time += c.frame_dt

    def settle(self, max_seconds: float = 3.0, speed: float = 0.03, min_seconds: float = 0.1,
               window: int = 6) -> float:
        """Step with grippers held until, over two windows of ``window`` frames in a row, 95 %
        of vertices moved slower than ``speed`` (m/s, net displacement over the window), or
        ``max_seconds`` of simulated time pass. Returns simulated seconds. Net displacement, not
        the last substep's velocity: a pile's contacts make vertices tremble in place by a
        fraction of a millimetre, which is not motion anyone would wait for."""
        frames, calm = 0, 0
        max_frames = int(round(max_seconds / self.config.frame_dt))
        min_frames = int(round(min_seconds / self.config.frame_dt))
        start = self.x.copy()
        while frames < max_frames:
            self.step()
            frames += 1
            if frames % window:
                continue
            # a percentile, so a few vertices still sliding in a pile do not keep it "moving"
            moved = np.percentile(np.linalg.norm(self.x - start, axis=1), 95) / (window * self.config.frame_dt)
            calm = calm + 1 if moved < speed else 0
            start = self.x.copy()
            if calm >= 2 and frames >= min_frames:
                break
        return frames * self.config.frame_dt

    def untangle(self) -> int:
        """Undo what has passed through the garment (``untangle.py``) by moving free vertices a
        little, and forget the contact sides remembered for them, which were read on the wrong
        side. Returns how many vertices moved."""
        moved = untangle(self.x, self.topology.faces, self.topology.edges, self.topology.adj_ptr, self.topology.adj,
                         self.topology.cell, self.inv_mass > 0.0, self.config.thickness)
        if moved.any():
            self.v[moved] = 0.0
            self._forget_sides(moved)
        return int(moved.sum())

    def _forget_sides(self, vertices: np.ndarray) -> None:
        """Drop the remembered contacts that involve any of ``vertices`` (V,) bool, keeping the
        rest in their sorted order; the next search reads those pairs' sides afresh."""
        c, count = self.contacts, int(self.contacts.count[0])
        keep = ~(vertices[c.vertex[:count]] | vertices[self.topology.faces[c.face[:count]]].any(axis=1))
        kept = int(keep.sum())
        for array in (c.vertex, c.face, c.side, c.bary):
            array[:kept] = array[:count][keep]
        c.count[0] = kept

    def edge_strain(self) -> np.ndarray:
        """(E,) relative stretch of each edge: length / rest length - 1."""
        edges = self.topology.edges
        lengths = np.linalg.norm(self.x[edges[:, 0]] - self.x[edges[:, 1]], axis=1)
        return lengths / self.topology.edge_rest - 1.0


@numba.njit(cache=True)
def _geodesic(adj_ptr, adj, rest, source):
    """(V,) shortest path lengths over mesh edges from ``source`` in the flat rest mesh
    (Dijkstra with a plain binary heap). Grid paths overestimate true geodesics by a few %."""
    n = adj_ptr.shape[0] - 1
    dist = np.full(n, np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while len(heap) > 0:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        for k in range(adj_ptr[i], adj_ptr[i + 1]):
            j = adj[k]
            nd = d + np.sqrt(dot(sub(rest, i, j), sub(rest, i, j)))
            if nd < dist[j]:
                dist[j] = nd
                heapq.heappush(heap, (nd, j))
    return dist


# ---- numba kernels --------------------------------------------------------------------------


@numba.njit(cache=True)
def _solve_distance(p, inv_mass, pairs, rest, alpha):
    for k in range(pairs.shape[0]):
        i, j = pairs[k, 0], pairs[k, 1]
        w = inv_mass[i] + inv_mass[j]
        if w == 0.0:
            continue
        dx = p[i, 0] - p[j, 0]
        dy = p[i, 1] - p[j, 1]
        dz = p[i, 2] - p[j, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        if length < 1e-12:
            continue
        s = -(length - rest[k]) / (w + alpha) / length
        p[i, 0] += s * inv_mass[i] * dx
        p[i, 1] += s * inv_mass[i] * dy
        p[i, 2] += s * inv_mass[i] * dz
        p[j, 0] -= s * inv_mass[j] * dx
        p[j, 1] -= s * inv_mass[j] * dy
        p[j, 2] -= s * inv_mass[j] * dz


@numba.njit(cache=True)
def _closest_on_triangle(p, v, a, b, c):
    """Barycentric weights (wa, wb, wc) of the point of triangle abc closest to vertex v, all
    rows of ``p`` (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = sub(p, b, a)
    ac = sub(p, c, a)
    ap = sub(p, v, a)
    d1 = dot(ab, ap)
    d2 = dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bp = sub(p, v, b)
    d3 = dot(ab, bp)
    d4 = dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return 1.0 - t, t, 0.0
    cp = sub(p, v, c)
    d5 = dot(ab, cp)
    d6 = dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - t, t
    denom = 1.0 / (va + vb + vc)
    return 1.0 - (vb + vc) * denom, vb * denom, vc * denom


@numba.njit(cache=True)
def _offset(p, v, a, b, c, wa, wb, wc):
    """p[v] minus the barycentric point (wa, wb, wc) of triangle abc."""
    return (p[v, 0] - wa * p[a, 0] - wb * p[b, 0] - wc * p[c, 0],
            p[v, 1] - wa * p[a, 1] - wb * p[b, 1] - wc * p[c, 1],
            p[v, 2] - wa * p[a, 2] - wb * p[b, 2] - wc * p[c, 2])


@numba.njit(cache=True)
def _is_near(adj_ptr, adj, v, a, b, c):
    """True when vertex v is a triangle corner or one of its neighbours (never a contact): a
    crease bends a sheet over its own next triangle, which is bending, not a collision. Only the
    1-ring: skipping the 2-ring too lets a sharp fold (a sleeve laid on the body) pass through
    itself."""
    if v == a or v == b or v == c:
        return True
    for k in range(adj_ptr[v], adj_ptr[v + 1]):
        u = adj[k]
        if u == a or u == b or u == c:
            return True
    return False


SEARCH_CHUNKS = 8  # faces are searched in this many slices in parallel and merged in order, so
# the contacts found do not depend on how many threads ran the slices
@numba.njit(cache=True, parallel=True)
def _find_contacts(p, vel, horizon, topology, thickness, contacts):
    """Vertex-triangle pairs that are, or within ``horizon`` seconds at their current velocities
    could come, closer than twice ``thickness``, replacing the ones in ``contacts`` (how many:
    ``contacts.count[0]``).

    Broad phase: each triangle's swept box, grown by that reach, visits the cells of a dense grid
    of swept vertex boxes (``geometry.box_grid``); a pair counts once, in the first cell both boxes
    share. A pair is kept when the vertex lies over the face (not beside an edge, where the
    normal says nothing about sides) within reach plus their relative travel over the horizon.
    Its side is the side it had at the last search if it was a pair then (the c_* arrays are kept
    sorted by face * V + vertex for that), else the side the vertex is on now: a pair seen while still apart keeps its
    true side even after a fast substep pushes the vertex through."""
    faces, adj_ptr, adj = topology.faces, topology.adj_ptr, topology.adj
    c_vertex, c_face, c_side = contacts.vertex, contacts.face, contacts.side
    n = p.shape[0]
    max_contacts = c_vertex.shape[0]
    previous = contacts.count[0]
    old_key = c_face[:previous] * n + c_vertex[:previous]
    old_side = c_side[:previous].copy()
    speed = np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2 + vel[:, 2] ** 2)
    # _solve_contacts acts on pairs nearer than 1.5 thickness; searching a little farther knots
    # the garment less (50-episode bench medians of crossings after a crumple, measured with the
    # 2-ring exclusion of 9dcd2aa: 26 at 2x, 42 at 1.5x)
    reach = 2.0 * thickness
    cell = topology.cell
    cell, origin, dims, box_min, box_max, lo, hi, start, entries = box_grid(p, vel, horizon, cell, int(np.ceil(reach / cell)) + 1)
    n_faces = faces.shape[0]
    found_vertex = np.empty((SEARCH_CHUNKS, max_contacts), dtype=np.int64)
    found_face = np.empty((SEARCH_CHUNKS, max_contacts), dtype=np.int64)
    found_bary = np.empty((SEARCH_CHUNKS, max_contacts, 3))
    found_side = np.empty((SEARCH_CHUNKS, max_contacts))
    found = np.zeros(SEARCH_CHUNKS, dtype=np.int64)
    for chunk in numba.prange(SEARCH_CHUNKS):
        count = 0
        box_lo = np.empty(3, dtype=np.int64)
        box_hi = np.empty(3, dtype=np.int64)
        face_min = np.empty(3)
        face_max = np.empty(3)
        for f in range(chunk * n_faces // SEARCH_CHUNKS, (chunk + 1) * n_faces // SEARCH_CHUNKS):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            normal, ok = unit_normal(p, a, b, c)
            if not ok:
                continue
            face_speed = max(speed[a], speed[b], speed[c])
            for axis in range(3):
                low, high = np.inf, -np.inf
                for corner in (a, b, c):
                    for point in (p[corner, axis], p[corner, axis] + vel[corner, axis] * horizon):
                        low, high = min(low, point), max(high, point)
                face_min[axis], face_max[axis] = low - reach, high + reach
                box_lo[axis] = max(int(np.floor((low - reach) / cell)) - origin[axis], 0)
                box_hi[axis] = min(int(np.floor((high + reach) / cell)) - origin[axis], dims[axis] - 1)
            for ix in range(box_lo[0], box_hi[0] + 1):
                for iy in range(box_lo[1], box_hi[1] + 1):
                    for iz in range(box_lo[2], box_hi[2] + 1):
                        cell_index = (ix * dims[1] + iy) * dims[2] + iz
                        for e in range(start[cell_index], start[cell_index + 1]):
                            v = entries[e]
                            if not meets_first_here(ix, iy, iz, v, lo, box_min, box_max, box_lo, face_min, face_max):
                                continue
                            plane = (p[v, 0] - p[a, 0]) * normal[0] + (p[v, 1] - p[a, 1]) * normal[1] \
                                + (p[v, 2] - p[a, 2]) * normal[2]
                            if abs(plane) > reach + (speed[v] + face_speed) * horizon:
                                continue  # too far from the face's plane to reach it in time
                            wa, wb, wc = _closest_on_triangle(p, v, a, b, c)
                            d = _offset(p, v, a, b, c, wa, wb, wc)
                            dist2 = dot(d, d)
                            side = dot(d, normal)
                            rel = _offset(vel, v, a, b, c, wa, wb, wc)
                            limit = reach + np.sqrt(dot(rel, rel)) * horizon
                            if dist2 > limit * limit or side * side < 0.5 * dist2 or count >= max_contacts:
                                continue
                            if _is_near(adj_ptr, adj, v, a, b, c):
                                continue
                            found_vertex[chunk, count] = v
                            found_face[chunk, count] = f
                            found_bary[chunk, count, 0] = wa
                            found_bary[chunk, count, 1] = wb
                            found_bary[chunk, count, 2] = wc
                            at = np.searchsorted(old_key, f * n + v)
                            if at < previous and old_key[at] == f * n + v:
                                found_side[chunk, count] = old_side[at]
                            else:
                                found_side[chunk, count] = 1.0 if side >= 0.0 else -1.0
                            count += 1
        found[chunk] = count
    _store_sorted(contacts, n, found, found_vertex, found_face, found_bary, found_side)


@numba.njit(cache=True)
def _store_sorted(contacts, n, found, found_vertex, found_face, found_bary, found_side):
    """Put the pairs each slice of the search ``found`` into ``contacts``, slice after slice up to
    its capacity, sorted by face * n + vertex. A function of its own, without ``parallel``: inside
    ``_find_contacts``, the in-place reordering of arrays taken from the named tuple swapped the
    sides of neighbouring pairs (seen checking the kernels bit for bit against the positional
    version; the same code there, on array arguments, was right)."""
    max_contacts = contacts.vertex.shape[0]
    count = 0
    for chunk in range(found.shape[0]):
        take = min(found[chunk], max_contacts - count)
        contacts.vertex[count:count + take] = found_vertex[chunk, :take]
        contacts.face[count:count + take] = found_face[chunk, :take]
        contacts.bary[count:count + take] = found_bary[chunk, :take]
        contacts.side[count:count + take] = found_side[chunk, :take]
        count += take
    order = np.argsort(contacts.face[:count] * n + contacts.vertex[:count], kind="mergesort")
    vertex, face = contacts.vertex[:count][order], contacts.face[:count][order]
    bary, side = contacts.bary[:count][order], contacts.side[:count][order]
    contacts.vertex[:count] = vertex
    contacts.face[:count] = face
    contacts.bary[:count] = bary
    contacts.side[:count] = side
    contacts.count[0] = count


@numba.njit(cache=True)
def _solve_contacts(p, x_prev, inv_mass, faces, contacts, solver, max_push):
    """Push each contact vertex to ``thickness`` on its recorded side of the triangle, then take
    ``contact_damping`` of the touching pair's approach along the normal this substep away (an
    inelastic contact, which is what stops a fast sheet at another rather than only slowing it
    by ``max_push`` a substep). Separating motion is left alone, or touching layers would stick
    together and a crumpled shirt could not fall open. Sliding meets Coulomb friction, scaled by
    how hard the pair was pressed together this substep (resting layers: their weight; a fling
    pulling layers apart: nothing), so a sleeve folded onto the body stays where it was laid
    instead of sliding off on the last of its stretch."""
    c_vertex, c_face, c_bary, c_side = contacts.vertex, contacts.face, contacts.bary, contacts.side
    thickness, contact_damping, friction = solver.thickness, solver.contact_damping, solver.friction
    for k in range(contacts.count[0]):
        v = c_vertex[k]
        f = c_face[k]
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        wa, wb, wc = c_bary[k, 0], c_bary[k, 1], c_bary[k, 2]
        normal, ok = unit_normal(p, a, b, c)
        if not ok or inv_mass[v] == 0.0:
            continue  # a grasped vertex would fling a triangle corner by gap / weight
        gap = c_side[k] * dot(_offset(p, v, a, b, c, wa, wb, wc), normal) - thickness
        if gap >= 0.5 * thickness:
            continue
        w = inv_mass[v] + wa * wa * inv_mass[a] + wb * wb * inv_mass[b] + wc * wc * inv_mass[c]
        pressed = 0.0  # this substep's normal correction (push, then approach removed): friction's load
        if gap < 0.0:
            # resolve deep contacts over several substeps: a full push of a sandwiched vertex
            # each substep would inject thickness / dt of velocity and keep piles jittering
            pressed = min(-gap, max_push)
            _push(p, inv_mass, v, a, b, c, wa, wb, wc, normal, pressed / w * c_side[k])
        rel = _offset(p, v, a, b, c, wa, wb, wc)  # relative motion of the pair this substep
        prev = _offset(x_prev, v, a, b, c, wa, wb, wc)
        rel = (rel[0] - prev[0], rel[1] - prev[1], rel[2] - prev[2])
        rel_n = dot(rel, normal)
        if c_side[k] * rel_n < 0.0:  # approaching: an inelastic contact stops it; it does not glue
            _push(p, inv_mass, v, a, b, c, wa, wb, wc, normal, -(contact_damping * rel_n / w))
            pressed += abs(contact_damping * rel_n)
        slide = (rel[0] - rel_n * normal[0], rel[1] - rel_n * normal[1], rel[2] - rel_n * normal[2])
        length = np.sqrt(dot(slide, slide))
        if pressed == 0.0 or length < 1e-12:
            continue
        _push(p, inv_mass, v, a, b, c, wa, wb, wc, slide, -(_friction_share(friction, pressed, length) / w))


@numba.njit(cache=True, inline="always")
def _friction_share(friction, pressed, slide):
    """Share of this substep's ``slide`` that Coulomb friction takes away, for the table and for
    cloth on cloth alike: all of it while it is under ``friction * pressed`` (static), else that
    much (kinetic). ``pressed`` is the substep's normal correction, which in a position-based
    solver stands for the normal force."""
    limit = friction * pressed
    return 1.0 if slide <= limit else limit / slide


@numba.njit(cache=True, inline="always")
def _push(p, inv_mass, v, a, b, c, wa, wb, wc, direction, s):
    """Move vertex v by ``s`` along ``direction`` and the triangle's point (wa, wb, wc) the other
    way, each by its share of inverse mass (momentum is kept)."""
    for axis in range(3):
        p[v, axis] += s * inv_mass[v] * direction[axis]
        p[a, axis] -= s * wa * inv_mass[a] * direction[axis]
        p[b, axis] -= s * wb * inv_mass[b] * direction[axis]
        p[c, axis] -= s * wc * inv_mass[c] * direction[axis]


@numba.njit(cache=True)
def _solve_ground(p, x_prev, inv_mass, radius, friction):
    """Keep vertices above the table, with Coulomb friction as a positional correction (XPBD
    paper) loaded by how deep the vertex was (``_friction_share``)."""
    for i in range(p.shape[0]):
        if inv_mass[i] == 0.0 or p[i, 2] >= radius:
            continue
        depth = radius - p[i, 2]
        p[i, 2] = radius
        tx = p[i, 0] - x_prev[i, 0]
        ty = p[i, 1] - x_prev[i, 1]
        slide = np.sqrt(tx * tx + ty * ty)
        scale = _friction_share(friction, depth, slide)
        p[i, 0] -= scale * tx
        p[i, 1] -= scale * ty


@numba.njit(cache=True)
def _solve_tethers(p, inv_mass, anchors, tether):
    """Long-range attachments: no vertex may be farther from a grasped vertex than its rest
    geodesic distance, which keeps a garment hanging from one point from stretching."""
    for k in range(anchors.shape[0]):
        a = anchors[k]
        for i in range(p.shape[0]):
            if inv_mass[i] == 0.0:
                continue
            d = sub(p, i, a)
            length = np.sqrt(dot(d, d))
            if length > tether[k, i]:
                s = tether[k, i] / length
                for axis in range(3):
                    p[i, axis] = p[a, axis] + s * d[axis]


@numba.njit(cache=True)
def _vertex_normals(p, faces):
    normals = np.zeros_like(p)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        n = cross(sub(p, b, a), sub(p, c, a))
        for axis in range(3):
            normals[a, axis] += n[axis]
            normals[b, axis] += n[axis]
            normals[c, axis] += n[axis]
    for i in range(p.shape[0]):
        norm = np.sqrt(normals[i, 0] ** 2 + normals[i, 1] ** 2 + normals[i, 2] ** 2)
        if norm > 1e-14:
            normals[i] /= norm
    return normals


@numba.njit(cache=True)
def _frame(state, topology, solver, grasp, contacts, searches):
    """One frame of ``substeps`` XPBD substeps with ``searches`` evenly spaced contact searches
    that sweep each vertex along ``state.motion`` (its velocity over the last frame); advances
    ``state`` and keeps the contacts found in ``contacts``."""
    x, v, inv_mass, motion = state.x, state.v, state.inv_mass, state.motion
    faces = topology.faces
    pin_vertex, pin_gripper, pin_offset = grasp.pin_vertex, grasp.pin_gripper, grasp.pin_offset
    grip_from, grip_to = grasp.grip_from, grasp.grip_to
    frame_dt, substeps, thickness, friction = solver.frame_dt, solver.substeps, solver.thickness, solver.friction
    stretch_compliance, bend_compliance = solver.stretch_compliance, solver.bend_compliance
    damping, air_drag, max_contact_speed = solver.damping, solver.air_drag, solver.max_contact_speed
    n = x.shape[0]
    dt = frame_dt / substeps
    alpha_stretch = stretch_compliance / (dt * dt)
    alpha_bend = bend_compliance / (dt * dt)
    max_push = max_contact_speed * dt
    interval = int(np.ceil(substeps / searches))
    normals = _vertex_normals(x, faces)
    decay = np.exp(-damping * dt)
    p = x.copy()
    for s in range(substeps):
        t = (s + 1.0) / substeps
        for i in range(n):
            if inv_mass[i] > 0.0:
                v[i, 2] += GRAVITY * dt
                vn = v[i, 0] * normals[i, 0] + v[i, 1] * normals[i, 1] + v[i, 2] * normals[i, 2]
                drag = min(air_drag * abs(vn) * dt, 1.0)
                for axis in range(3):
                    v[i, axis] = v[i, axis] * decay - drag * vn * normals[i, axis]
            for axis in range(3):
                p[i, axis] = x[i, axis] + v[i, axis] * dt
        for k in range(pin_vertex.shape[0]):
            g = pin_gripper[k]
            for axis in range(3):
                p[pin_vertex[k], axis] = (grip_from[g, axis] + t * (grip_to[g, axis] - grip_from[g, axis])
                                          + pin_offset[k, axis])
        if s % interval == 0:
            _find_contacts(x, motion, interval * dt, topology, thickness, contacts)
        _solve_distance(p, inv_mass, topology.edges, topology.edge_rest, alpha_stretch)
        _solve_distance(p, inv_mass, topology.bends, topology.bend_rest, alpha_bend)
        _solve_tethers(p, inv_mass, grasp.anchors, grasp.tether)
        _solve_contacts(p, x, inv_mass, faces, contacts, solver, max_push)
        _solve_ground(p, x, inv_mass, 0.5 * thickness, friction)
        for i in range(n):
            for axis in range(3):
                v[i, axis] = (p[i, axis] - x[i, axis]) / dt
                x[i, axis] = p[i, axis]
