"""A small XPBD cloth solver compiled with numba.

Why our own: packaged simulators were too slow or unstable on a 2-core CPU, or remeshed the
garment and lost vertex identity (see issue 3). This one keeps the template's vertices.

Each frame runs ``substeps`` small XPBD steps ("small steps" XPBD: one Gauss-Seidel pass per
substep, which is stiffer per unit of work than many iterations of one big step):
predict -> kinematic pins -> stretch and bending distance constraints -> vertex-triangle
self-collision -> table contact with Coulomb friction -> velocities. Self-collision contacts are
found through a spatial hash every few substeps, with a search radius that grows with the
fastest vertex's speed, so a fast fling does not tunnel. Grasps are kinematic pins (inverse mass
0) that follow a gripper position. Everything is deterministic for the same inputs.

World frame: metres, z up, table plane at z = 0.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numba
import numpy as np

from robot_worker.sim.garment import LAYER_GAP, GarmentMesh

GRAVITY = -9.81


@dataclass(frozen=True)
class ClothConfig:
    """Solver settings. Defaults were tuned for ~2 cm grids of cotton-like shirts."""

    frame_dt: float = 1.0 / 60.0
    substeps: int = 12
    # XPBD compliance (inverse stiffness, m/N): 0 is inextensible; bending is soft
    stretch_compliance: float = 0.0
    bend_compliance: float = 1.0  # stiffer bending pairs fight the self-contacts and jitter, and spring folds open
    # collision thickness between cloth sheets and the radius of a vertex on the table
    thickness: float = LAYER_GAP
    friction: float = 0.6
    # linear velocity damping (1/s) and air drag along the surface normal (1/m)
    damping: float = 0.4
    air_drag: float = 2.0
    density: float = 0.2  # kg/m^2 of one layer
    collide_every: int = 12  # substeps between self-collision searches
    max_contacts_per_vertex: int = 8
    max_contact_speed: float = 0.3  # m/s a self-contact may push a vertex apart
    contact_damping: float = 0.3  # share of touching layers' normal relative motion removed per substep


class Cloth:
    """Positions and velocities of a garment mesh plus the constraints that move them.

    ``x`` and ``v`` are (V, 3) float64 in the world frame. Grippers are given as positions
    (G, 3); ``pin(vertices, gripper)`` attaches vertices rigidly to a gripper."""

    def __init__(self, mesh: GarmentMesh, config: ClothConfig | None = None) -> None:
        self.mesh = mesh
        self.config = config or ClothConfig()
        self.faces = mesh.faces.astype(np.int64)
        self.x = mesh.canonical.astype(np.float64).copy()
        self.v = np.zeros_like(self.x)
        self.edges, self.bends = _constraint_pairs(self.faces)
        rest_3d = mesh.rest.astype(np.float64)
        # rest lengths from the flat template: the garment's bending rest state is flat
        self.edge_rest = np.linalg.norm(rest_3d[self.edges[:, 0]] - rest_3d[self.edges[:, 1]], axis=1)
        self.bend_rest = np.linalg.norm(rest_3d[self.bends[:, 0]] - rest_3d[self.bends[:, 1]], axis=1)
        self.adj_ptr, self.adj = _adjacency(len(self.x), self.edges)
        vertex_mass = self.config.density * 2 * mesh.area / len(self.x)
        self.base_inv_mass = np.full(len(self.x), 1.0 / vertex_mass)
        self.pin_vertex = np.zeros(0, dtype=np.int64)
        self.pin_gripper = np.zeros(0, dtype=np.int64)
        self.pin_offset = np.zeros((0, 3))
        self.anchors = np.zeros(0, dtype=np.int64)  # one grasped vertex per gripper
        self.tether = np.zeros((0, len(self.x)))  # (K, V) rest geodesic distances from anchors
        self.grippers = np.zeros((2, 3))
        self.sim_time = 0.0
        self.cell = float(self.edge_rest.max())

    # ---- state -------------------------------------------------------------------------
    def set_state(self, x: np.ndarray, v: np.ndarray | None = None) -> None:
        """Replace positions (V, 3) world frame (and velocities, zero if None); drops pins."""
        if x.shape != self.x.shape:
            raise ValueError(f"positions must be {self.x.shape}, got {x.shape}")
        self.x = np.asarray(x, dtype=np.float64).copy()
        self.v = np.zeros_like(self.x) if v is None else np.asarray(v, dtype=np.float64).copy()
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
        self.tether = np.vstack([self.tether, _geodesic(self.adj_ptr, self.adj, self.mesh.rest, anchor)[None]])

    def release(self, gripper: int | None = None) -> None:
        """Let go of one gripper's vertices, or of all of them."""
        keep = np.zeros(len(self.pin_vertex), dtype=bool) if gripper is None else self.pin_gripper != gripper
        anchor_gripper = np.array([self.pin_gripper[self.pin_vertex == a][0] for a in self.anchors], dtype=np.int64)
        keep_anchor = np.zeros(len(self.anchors), dtype=bool) if gripper is None else anchor_gripper != gripper
        self.pin_vertex, self.pin_gripper, self.pin_offset = (
            self.pin_vertex[keep], self.pin_gripper[keep], self.pin_offset[keep])
        self.anchors, self.tether = self.anchors[keep_anchor], self.tether[keep_anchor]

    @property
    def inv_mass(self) -> np.ndarray:
        inv = self.base_inv_mass.copy()
        inv[self.pin_vertex] = 0.0
        return inv

    # ---- stepping ------------------------------------------------------------------------
    def step(self, grippers_next: np.ndarray | None = None) -> None:
        """Advance one frame; pinned vertices move linearly from the current gripper positions
        to ``grippers_next`` (G, 3) across the substeps."""
        c = self.config
        target = self.grippers if grippers_next is None else np.asarray(grippers_next, dtype=np.float64)
        _frame(self.x, self.v, self.inv_mass, self.faces, self.edges, self.edge_rest, self.bends,
               self.bend_rest, self.adj_ptr, self.adj, self.pin_vertex, self.pin_gripper, self.pin_offset,
               self.anchors, self.tether,
               self.grippers.copy(), target.copy(), c.frame_dt, c.substeps, c.stretch_compliance,
               c.bend_compliance, c.thickness, c.friction, c.damping, c.air_drag, c.collide_every,
               c.max_contacts_per_vertex, self.cell, c.max_contact_speed, c.contact_damping)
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

    def edge_strain(self) -> np.ndarray:
        """(E,) relative stretch of each edge: length / rest length - 1."""
        lengths = np.linalg.norm(self.x[self.edges[:, 0]] - self.x[self.edges[:, 1]], axis=1)
        return lengths / self.edge_rest - 1.0


def _constraint_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique mesh edges (E, 2) and bending pairs (B, 2): the two vertices opposite each interior
    edge (a distance constraint across the hinge resists folding)."""
    half = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(half, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opposite = key[order], opposite[order]
    edges, first = np.unique(key, axis=0, return_index=True)
    same = np.all(key[1:] == key[:-1], axis=1)
    bends = np.column_stack([opposite[:-1][same], opposite[1:][same]])
    return edges.astype(np.int64), bends.astype(np.int64)


def _adjacency(n: int, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR vertex neighbours: ``adj[ptr[i]:ptr[i+1]]`` are the neighbours of vertex i."""
    both = np.vstack([edges, edges[:, ::-1]])
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, both[:, 0] + 1, 1)
    return np.cumsum(ptr), both[:, 1].copy()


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
            nd = d + np.sqrt(_dot(_sub(rest, i, j), _sub(rest, i, j)))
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


@numba.njit(cache=True, inline="always")
def _sub(p, i, j):
    return (p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2])


@numba.njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True, inline="always")
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@numba.njit(cache=True)
def _closest_on_triangle(p, v, a, b, c):
    """Barycentric weights (wa, wb, wc) of the point of triangle abc closest to vertex v, all
    rows of ``p`` (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = _sub(p, b, a)
    ac = _sub(p, c, a)
    ap = _sub(p, v, a)
    d1 = _dot(ab, ap)
    d2 = _dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bp = _sub(p, v, b)
    d3 = _dot(ab, bp)
    d4 = _dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return 1.0 - t, t, 0.0
    cp = _sub(p, v, c)
    d5 = _dot(ab, cp)
    d6 = _dot(ac, cp)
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
def _unit_normal(p, a, b, c):
    """Unit normal of triangle abc and whether it is well defined."""
    n = _cross(_sub(p, b, a), _sub(p, c, a))
    norm = np.sqrt(_dot(n, n))
    if norm < 1e-14:
        return (0.0, 0.0, 0.0), False
    return (n[0] / norm, n[1] / norm, n[2] / norm), True


@numba.njit(cache=True)
def _offset(p, v, a, b, c, wa, wb, wc):
    """p[v] minus the barycentric point (wa, wb, wc) of triangle abc."""
    return (p[v, 0] - wa * p[a, 0] - wb * p[b, 0] - wc * p[c, 0],
            p[v, 1] - wa * p[a, 1] - wb * p[b, 1] - wc * p[c, 1],
            p[v, 2] - wa * p[a, 2] - wb * p[b, 2] - wc * p[c, 2])


@numba.njit(cache=True)
def _is_near(adj_ptr, adj, v, a, b, c):
    """True when vertex v is a triangle corner or a neighbour of one (never a contact)."""
    if v == a or v == b or v == c:
        return True
    for k in range(adj_ptr[v], adj_ptr[v + 1]):
        u = adj[k]
        if u == a or u == b or u == c:
            return True
    return False


@numba.njit(cache=True)
def _find_contacts(p, faces, adj_ptr, adj, radius, cell, max_contacts, c_vertex, c_face, c_bary, c_side):
    """Vertex-triangle pairs closer than ``radius``, via a hashed grid of vertices. Records each
    pair's barycentric weights and which side of the triangle the vertex is on now."""
    n = p.shape[0]
    table_size = 2 * n
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        ix = int(np.floor(p[i, 0] / cell))
        iy = int(np.floor(p[i, 1] / cell))
        iz = int(np.floor(p[i, 2] / cell))
        keys[i] = abs((ix * 92837111) ^ (iy * 689287499) ^ (iz * 283923481)) % table_size
    start = np.zeros(table_size + 1, dtype=np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for k in range(table_size):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    entries = np.empty(n, dtype=np.int64)
    for i in range(n):
        entries[fill[keys[i]]] = i
        fill[keys[i]] += 1
    count = 0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        bx0 = min(p[a, 0], p[b, 0], p[c, 0]) - radius
        bx1 = max(p[a, 0], p[b, 0], p[c, 0]) + radius
        by0 = min(p[a, 1], p[b, 1], p[c, 1]) - radius
        by1 = max(p[a, 1], p[b, 1], p[c, 1]) + radius
        bz0 = min(p[a, 2], p[b, 2], p[c, 2]) - radius
        bz1 = max(p[a, 2], p[b, 2], p[c, 2]) + radius
        lo0, hi0 = int(np.floor(bx0 / cell)), int(np.floor(bx1 / cell))
        lo1, hi1 = int(np.floor(by0 / cell)), int(np.floor(by1 / cell))
        lo2, hi2 = int(np.floor(bz0 / cell)), int(np.floor(bz1 / cell))
        normal, ok = _unit_normal(p, a, b, c)
        if not ok:
            continue
        for ix in range(lo0, hi0 + 1):
            for iy in range(lo1, hi1 + 1):
                for iz in range(lo2, hi2 + 1):
                    key = abs((ix * 92837111) ^ (iy * 689287499) ^ (iz * 283923481)) % table_size
                    for e in range(start[key], start[key + 1]):
                        v = entries[e]
                        if (p[v, 0] < bx0 or p[v, 0] > bx1 or p[v, 1] < by0 or p[v, 1] > by1
                                or p[v, 2] < bz0 or p[v, 2] > bz1):
                            continue
                        if _is_near(adj_ptr, adj, v, a, b, c):
                            continue
                        wa, wb, wc = _closest_on_triangle(p, v, a, b, c)
                        d = _offset(p, v, a, b, c, wa, wb, wc)
                        dist2 = _dot(d, d)
                        side = _dot(d, normal)
                        # only vertices over the face (offset along the normal): beside an edge
                        # the normal says nothing about which side the vertex is on
                        if dist2 > radius * radius or side * side < 0.5 * dist2 or count >= max_contacts:
                            continue
                        c_vertex[count] = v
                        c_face[count] = f
                        c_bary[count, 0] = wa
                        c_bary[count, 1] = wb
                        c_bary[count, 2] = wc
                        c_side[count] = 1.0 if side >= 0.0 else -1.0
                        count += 1
    return count


@numba.njit(cache=True)
def _solve_contacts(p, x_prev, inv_mass, faces, count, c_vertex, c_face, c_bary, c_side, thickness, max_push,
                    contact_damping):
    """Push each contact vertex to ``thickness`` on its recorded side of the triangle, then take
    ``contact_damping`` of the touching pair's relative motion along the normal this substep
    away (an inelastic contact): without it resting layers trade pushes and a pile keeps
    trembling. Sliding is left free, so a fling can still pull layers apart."""
    for k in range(count):
        v = c_vertex[k]
        f = c_face[k]
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        wa, wb, wc = c_bary[k, 0], c_bary[k, 1], c_bary[k, 2]
        normal, ok = _unit_normal(p, a, b, c)
        if not ok or inv_mass[v] == 0.0:
            continue  # a grasped vertex would fling a triangle corner by gap / weight
        gap = c_side[k] * _dot(_offset(p, v, a, b, c, wa, wb, wc), normal) - thickness
        if gap >= 0.5 * thickness:
            continue
        w = inv_mass[v] + wa * wa * inv_mass[a] + wb * wb * inv_mass[b] + wc * wc * inv_mass[c]
        if gap < 0.0:
            # resolve deep contacts over several substeps: a full push of a sandwiched vertex
            # each substep would inject thickness / dt of velocity and keep piles jittering
            s = max(gap, -max_push) / w * -c_side[k]
            for axis in range(3):
                p[v, axis] += s * inv_mass[v] * normal[axis]
                p[a, axis] -= s * wa * inv_mass[a] * normal[axis]
                p[b, axis] -= s * wb * inv_mass[b] * normal[axis]
                p[c, axis] -= s * wc * inv_mass[c] * normal[axis]
        rel_n = 0.0  # relative motion of the pair along the normal this substep
        for axis in range(3):
            rel_n += normal[axis] * ((p[v, axis] - x_prev[v, axis]) - (wa * (p[a, axis] - x_prev[a, axis])
                                                                      + wb * (p[b, axis] - x_prev[b, axis])
                                                                      + wc * (p[c, axis] - x_prev[c, axis])))
        s = contact_damping * rel_n / w
        for axis in range(3):
            p[v, axis] -= s * inv_mass[v] * normal[axis]
            p[a, axis] += s * wa * inv_mass[a] * normal[axis]
            p[b, axis] += s * wb * inv_mass[b] * normal[axis]
            p[c, axis] += s * wc * inv_mass[c] * normal[axis]


@numba.njit(cache=True)
def _solve_ground(p, x_prev, inv_mass, radius, friction):
    """Keep vertices above the table; Coulomb friction as a positional correction (XPBD paper):
    tangential motion under ``friction * depth`` is cancelled, faster motion is slowed by it."""
    for i in range(p.shape[0]):
        if inv_mass[i] == 0.0 or p[i, 2] >= radius:
            continue
        depth = radius - p[i, 2]
        p[i, 2] = radius
        tx = p[i, 0] - x_prev[i, 0]
        ty = p[i, 1] - x_prev[i, 1]
        slide = np.sqrt(tx * tx + ty * ty)
        limit = friction * depth
        scale = 1.0 if slide <= limit else limit / slide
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
            d = _sub(p, i, a)
            length = np.sqrt(_dot(d, d))
            if length > tether[k, i]:
                s = tether[k, i] / length
                for axis in range(3):
                    p[i, axis] = p[a, axis] + s * d[axis]


@numba.njit(cache=True)
def _vertex_normals(p, faces):
    normals = np.zeros_like(p)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        n = _cross(_sub(p, b, a), _sub(p, c, a))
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
def _frame(x, v, inv_mass, faces, edges, edge_rest, bends, bend_rest, adj_ptr, adj, pin_vertex,
           pin_gripper, pin_offset, anchors, tether, grip_from, grip_to, frame_dt, substeps, stretch_compliance,
           bend_compliance, thickness, friction, damping, air_drag, collide_every, max_per_vertex, cell,
           max_contact_speed, contact_damping):
    n = x.shape[0]
    dt = frame_dt / substeps
    alpha_stretch = stretch_compliance / (dt * dt)
    alpha_bend = bend_compliance / (dt * dt)
    max_contacts = max_per_vertex * n
    c_vertex = np.empty(max_contacts, dtype=np.int64)
    c_face = np.empty(max_contacts, dtype=np.int64)
    c_bary = np.empty((max_contacts, 3))
    c_side = np.empty(max_contacts)
    count = 0
    max_push = max_contact_speed * dt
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
        if s % collide_every == 0:
            speed = 0.0
            for i in range(n):
                speed = max(speed, np.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2))
            radius = thickness + min(2.0 * speed * dt * collide_every, 0.5 * cell)
            count = _find_contacts(x, faces, adj_ptr, adj, radius, cell, max_contacts,
                                   c_vertex, c_face, c_bary, c_side)
        _solve_distance(p, inv_mass, edges, edge_rest, alpha_stretch)
        _solve_distance(p, inv_mass, bends, bend_rest, alpha_bend)
        _solve_tethers(p, inv_mass, anchors, tether)
        _solve_contacts(p, x, inv_mass, faces, count, c_vertex, c_face, c_bary, c_side, thickness, max_push,
                        contact_damping)
        _solve_ground(p, x, inv_mass, 0.5 * thickness, friction)
        for i in range(n):
            for axis in range(3):
                v[i, axis] = (p[i, axis] - x[i, axis]) / dt
                x[i, axis] = p[i, axis]
