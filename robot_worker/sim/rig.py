"""A simulated dual-arm rig: a garment on a table, two arms with reach limits, an overhead
RGB-D camera, the primitives (fling, pick_and_place, drag) and the initial-state recipes.

World frame: metres, z up, table at z = 0 centred on the origin; the robots stand at -y.
Every primitive takes world-frame xyz points (3,) and returns an ``Outcome``; a grasp fails
when a pick point is not on the cloth or is out of its arm's reach.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
import numpy as np

from robot_worker.rig import Frame
from robot_worker.sim.camera import Camera, back_project, render, shade, vertex_colours
from robot_worker.sim.cloth import Cloth, ClothConfig
from robot_worker.sim.crossings import count_crossings
from robot_worker.sim.garment import LAYER_GAP, GarmentTemplate
from robot_worker.sim.metrics import Metrics, canonical_distances, coverage, fold_states, iou
from store.enums import InitRecipe, draw_init_recipe

ARM_BASES = np.array([[-0.45, -0.75, 0.0], [0.45, -0.75, 0.0]])  # arm 0 takes the smaller x
REACH = 1.2  # horizontal reach of each arm from its base (m)
MAX_HEIGHT = 1.0  # highest a gripper may go (m)
GRASP_TOLERANCE = 0.03  # a pick point farther than this from every vertex misses the cloth
GRIPPER_RADIUS = 0.02  # vertices this close to the grasped vertex are held (through layers)
# held cloth may be pulled this much (of its length along the garment) past taut before it
# slips out of a grip, about the solver's own stretch (edge strain p95 3-4 %): a shirt lying flat
# is exactly taut from cuff to cuff, and with no give both stacks slipped on rounding alone
HELD_STRETCH = 0.05
FLING_LINE_Y = -0.35  # where the grippers hold the garment up before flinging it forward
FLING_HEIGHT = 0.85
MAX_FLING_WIDTH = 0.9
FOLD_LIFT_FRACTION, MIN_FOLD_LIFT, MAX_FOLD_LIFT = 0.4, 0.05, 0.3  # fold arc height: of the distance, m, m
PLACE_HEIGHT = 0.02  # grippers open this high above the table
CARRY_SECONDS_PER_M, MIN_CARRY_SECONDS = 2.0, 0.6  # carry duration: per metre moved, at least
# how long the cloth lies before a crossings figure is taken (issue 33): straight after the
# untangling pass the count read 0, and 1 s of the cloth's own settle brought 0-29 back
REST_SECONDS = 1.0
# a random lift whose drop leaves cloth beyond both arms' reach is lifted again from a new flat
# pose, at most this many times (issue 33: long sleeve seed 6 landed 2.8 % of its vertices out of
# reach and 3 of its flings failed on a grasp no arm could make)
MAX_CRUMPLES = 5
CROSSINGS_LABEL = f"after {REST_SECONDS:g} s rest, before recovery"  # what every crossings figure says it is

@dataclass(frozen=True)
class Outcome:
    ok: bool
    reason: str  # "" when ok, else why the primitive did not run
    sim_seconds: float
    wall_seconds: float


class GraspError(Exception):
    """A pick point is not on the cloth or out of reach (turned into a failed Outcome)."""


class SimRig:
    """The simulated rig the robot worker drives. Deterministic for (template, seed)."""

    def __init__(self, template: GarmentTemplate, seed: int, *, camera: Camera | None = None,
                 cloth_config: ClothConfig | None = None, recovery: bool = True) -> None:
        """``recovery``: whether the crumple and every primitive end with the untangling pass
        (``recover``). Off, they end with the solver's own state, so a crossings figure can be
        taken after a ``rest`` and before any recovery step, and ``recover`` called after it."""
        self.template = template
        self.recovery = recovery
        self.mesh = template.mesh()
        self.camera = camera or Camera()
        self.cloth = Cloth(self.mesh, cloth_config)
        self.rng = np.random.default_rng(seed)
        self.colours = vertex_colours(self.mesh.nocs, self.mesh.layer)
        self.canonical_mask = render(self.mesh.canonical, self.mesh.faces, self.camera).mask

    # ---- state ---------------------------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """(V, 3) world-frame vertex positions."""
        return self.cloth.x

    def reset(self, recipe: InitRecipe | str | None = None) -> tuple[InitRecipe, Outcome]:
        """Put the garment in a new initial state: a random lift and drop or one corner of a
        flat garment picked and placed (drawn by ``INIT_RECIPE_WEIGHTS``), unless ``recipe``
        names one. A random lift that drops the cloth partly out of both arms' reach is lifted
        again from a new flat pose (``MAX_CRUMPLES`` tries in all): an episode that starts with
        cloth no arm can grasp measures the rig's reach, not the policy. A flat garment placed
        by a corner may keep a far corner out of reach (a flat pose often does), which a drag
        brings back, so that recipe is not redone."""
        start = time.perf_counter()
        if recipe is None:
            recipe = draw_init_recipe(self.rng.random())
        elif recipe not in {r.value for r in InitRecipe}:
            raise ValueError(f"unknown initial recipe {recipe!r}; choose {', '.join(r.value for r in InitRecipe)}")
        recipe = InitRecipe(recipe)
        sim_seconds = 0.0
        for _ in range(MAX_CRUMPLES):
            self.cloth.set_state(self._random_flat_pose())
            self.cloth.sim_time = 0.0
            # finer substeps than a primitive's: a shirt dropped onto itself here would otherwise
            # start the episode with sheets through each other, which no fling can undo
            with self.cloth.substepping(self.cloth.config.crumple_substeps):
                if recipe is InitRecipe.random_lift:
                    self._random_lift()
                else:
                    self._corner_pick_and_place()
            sim_seconds += self.cloth.sim_time
            if recipe is not InitRecipe.random_lift or self.all_in_reach():
                break
        self.cloth.sim_time = sim_seconds
        return recipe, Outcome(True, "", self.cloth.sim_time, time.perf_counter() - start)

    def _random_flat_pose(self) -> np.ndarray:
        angle = self.rng.uniform(-np.pi / 6, np.pi / 6)
        c, s = np.cos(angle), np.sin(angle)
        x = self.mesh.canonical.copy()
        x[:, :2] = x[:, :2] @ np.array([[c, s], [-s, c]]) + self.rng.uniform(-0.08, 0.08, 2)
        return x

    def _random_lift(self) -> None:
        vertex = int(self.rng.integers(self.mesh.n_vertices))
        height = self.rng.uniform(0.5, 1.0)
        above = np.array([*self.rng.uniform(-0.15, 0.15, 2), height])
        self._grasp_vertices([vertex], [self.cloth.x[vertex].copy()])
        self._move([above], duration=max(height, 0.5))
        self._hold(0.3)
        # released and settled as ``_land`` does, but at the crumple's own substeps (landing_substeps
        # may be finer than a configured crumple's, and the lift's states were found without them)
        self.cloth.release()
        self.cloth.settle(max_seconds=3.0)
        self._recover_if_on()

    def _corner_pick_and_place(self) -> None:
        names = ("right_hem", "left_hem", "right_cuff", "left_cuff", "right_shoulder", "left_shoulder")
        vertex = self.mesh.keypoints[names[int(self.rng.integers(len(names)))]]
        start = self.cloth.x[vertex].copy()
        direction = self.rng.uniform(-np.pi, np.pi)
        target = start + self.rng.uniform(0.2, 0.4) * np.array([np.cos(direction), np.sin(direction), 0.0])
        target[:2] = np.clip(target[:2], -0.6, 0.6)
        self._grasp_vertices([vertex], [start])
        self._carry([start], [target], lift=0.15)

    def rest(self, seconds: float = REST_SECONDS) -> Outcome:
        """Let the cloth lie for ``seconds`` of simulated time under gravity and contact, held by
        nothing, as a real rig's cloth lies between primitives: the solver's own step, nothing
        reset and no untangling pass. What the recovery step hid comes back here (a layer left
        resting on the wrong side of another is pushed through it), so crossings are counted
        after this."""
        if seconds < 0:
            raise ValueError(f"seconds must be >= 0, got {seconds}")
        start_wall, start_sim = time.perf_counter(), self.cloth.sim_time
        self.cloth.release()
        self._hold(seconds)
        return Outcome(True, "", self.cloth.sim_time - start_sim, time.perf_counter() - start_wall)

    def rested_crossings(self, seconds: float = REST_SECONDS) -> int:
        """``rest`` for ``seconds``, then count the crossings (``crossings.count_crossings``): the
        one way a test or bench takes a crossings figure, labelled ``CROSSINGS_LABEL``. Only on a
        rig with ``recovery`` off, and before its ``recover``: a figure taken straight after the
        untangling pass read 0 while the solver still let cloth through cloth."""
        if self.recovery:
            raise RuntimeError("a crossings figure is taken before any recovery step: make the rig with recovery=False")
        self.rest(seconds)
        return count_crossings(self.positions, self.mesh)

    def recover(self) -> int:
        """The recovery step: undo what has passed through the garment (``Cloth.untangle``).
        Returns how many vertices it moved. Never the state a crossings figure is taken from."""
        return self.cloth.untangle()

    # ---- observation and metrics -----------------------------------------------------------
    def observe(self) -> Frame:
        """Render the camera's RGB-D frame and the partial point cloud with ground truth."""
        out = render(self.cloth.x, self.mesh.faces, self.camera)
        rgb = shade(out, self.mesh.faces, self.colours, self.camera)
        depth = out.depth.copy()
        if self.camera.depth_noise > 0:
            depth += self.rng.normal(0.0, self.camera.depth_noise, depth.shape).astype(np.float32)
        mask = out.mask
        corners = self.mesh.faces[out.face[mask]]  # (N, 3) vertex ids
        weights = out.bary[mask]  # (N, 3)
        nocs = (self.mesh.nocs[corners] * weights[:, :, None]).sum(axis=1)
        vertex = corners[np.arange(len(corners)), weights.argmax(axis=1)]
        return Frame(
            rgb=rgb, depth=depth, mask=mask,
            points_xyz=back_project(depth, mask, self.camera).astype(np.float32),
            points_rgb=rgb[mask], points_nocs=nocs.astype(np.float32),
            points_vertex=vertex.astype(np.int32),
            intrinsics=self.camera.intrinsics.copy(), extrinsics=self.camera.extrinsics.copy(),
        )

    def metrics(self) -> Metrics:
        """Coverage and IoU from the camera mask; distances and fold states from vertices."""
        mask = render(self.cloth.x, self.mesh.faces, self.camera).mask
        d_canon, d_align = canonical_distances(self.cloth.x, self.mesh)
        fold1, fold2 = fold_states(self.cloth.x, self.mesh)
        return Metrics(coverage(mask, self.canonical_mask), iou(mask, self.canonical_mask),
                       d_canon, d_align, fold1, fold2)

    # ---- primitives ------------------------------------------------------------------------
    def fling(self, p1: np.ndarray, p2: np.ndarray) -> Outcome:
        """Grasp p1 and p2, lift and stretch them apart along x, swing forward (+y) and back
        while lowering, so the garment lays out flat in front of the robots; release."""
        return self._run(lambda: self._fling(p1, p2), [p1, p2])

    def pick_and_place(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
                       q2: np.ndarray | None = None) -> Outcome:
        """Pick p1 (and p2), carry it over an arc to q1 (and q2), release. The arc's height is
        a little under half the carry distance (5 to 30 cm), as a person folding lifts: the cloth
        between grasp and fold line swings over it, neither dragged nor pulled taut."""
        picks, places = _pairs(p1, q1, p2, q2)
        distance = max(float(np.linalg.norm(q[:2] - p[:2])) for p, q in zip(picks, places))
        lift = float(np.clip(FOLD_LIFT_FRACTION * distance, MIN_FOLD_LIFT, MAX_FOLD_LIFT))
        return self._run(lambda: self._pick_place(picks, places, lift=lift), picks + places)

    def drag(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
             q2: np.ndarray | None = None) -> Outcome:
        """Slide the garment along the table: grasp p1 (p2), pull it low to q1 (q2), release."""
        picks, places = _pairs(p1, q1, p2, q2)
        return self._run(lambda: self._pick_place(picks, places, lift=0.02), picks + places)

    def all_in_reach(self) -> bool:
        """Whether an arm reaches every vertex of the garment (``reachable`` for each)."""
        apart = np.linalg.norm(self.cloth.x[:, None, :2] - ARM_BASES[None, :, :2], axis=2).min(axis=1)
        return bool(((apart <= REACH) & (self.cloth.x[:, 2] <= MAX_HEIGHT)).all())

    def reachable(self, point: np.ndarray) -> bool:
        """Whether either arm can reach a world-frame point."""
        return self._arm_for(np.asarray(point, dtype=float)) is not None

    # ---- internals -------------------------------------------------------------------------
    def _run(self, action, points: list[np.ndarray]) -> Outcome:
        start_wall, start_sim = time.perf_counter(), self.cloth.sim_time
        try:
            for point in points:
                _check_point(point)
            action()
        except GraspError as error:
            self.cloth.release()
            return Outcome(False, str(error), self.cloth.sim_time - start_sim, time.perf_counter() - start_wall)
        return Outcome(True, "", self.cloth.sim_time - start_sim, time.perf_counter() - start_wall)

    def _arm_for(self, point: np.ndarray) -> int | None:
        distances = np.linalg.norm(ARM_BASES[:, :2] - point[:2], axis=1)
        order = np.argsort(distances)
        return int(order[0]) if distances[order[0]] <= REACH and point[2] <= MAX_HEIGHT else None

    def _grasp_points(self, picks: list[np.ndarray]) -> tuple[list[int], list[np.ndarray]]:
        """The vertex nearest each pick point and where it is, after checking the points are
        in reach, on the cloth and far enough apart for two grippers."""
        vertices, starts = [], []
        for point in picks:
            if self._arm_for(point) is None:
                raise GraspError(f"out of reach: {np.round(point, 3).tolist()}")
            distance = np.linalg.norm(self.cloth.x - point, axis=1)
            nearest = int(np.argmin(distance))
            if distance[nearest] > GRASP_TOLERANCE:
                raise GraspError(f"not on the cloth: {np.round(point, 3).tolist()}")
            vertices.append(nearest)
            starts.append(self.cloth.x[nearest].copy())
        if len(starts) == 2 and np.linalg.norm(starts[0] - starts[1]) < 2 * GRIPPER_RADIUS:
            raise GraspError("the two grasp points are closer than the grippers allow")
        return vertices, starts

    def _grasp_vertices(self, vertices: list[int], starts: list[np.ndarray],
                        ends: list[np.ndarray] | None = None) -> None:
        """Each gripper closes on the stack of layers around its vertex. With two grippers going
        from ``starts`` to ``ends``, a held pair (one vertex in each grip) that lies, at either
        end, farther apart than the cloth between them is long along the garment (give or take
        ``HELD_STRETCH``) slips out of the grip: pulling would tear that cloth, and on a real rig
        it slides out instead. The grippers only translate, so each held vertex keeps its offset
        from its gripper, and on the primitives' moves (straight, or one gripper vector
        throughout) a pair is never farther apart than at one of the ends. With both grippers on
        one cuff, each also closed on the body's side seam below, and the seam between them was
        held stretched 4.5x for a whole fling. A guard by distance along the garment alone
        (nothing held nearer to the other grip than the grasped vertices) let each gripper keep
        only its own vertex: short sleeve seed 7's fold1 held 1 of the 5 under each gripper. The
        grasped vertices themselves are always held."""
        self.cloth.release()
        taken = np.zeros(self.mesh.n_vertices, dtype=bool)
        stacks = []
        for vertex in vertices:
            held = (np.linalg.norm(self.cloth.x - self.cloth.x[vertex], axis=1) < GRIPPER_RADIUS) & ~taken
            taken |= held
            stacks.append(np.flatnonzero(held))
        if len(vertices) == 2:
            now = self.cloth.x[stacks[1], None] - self.cloth.x[None, stacks[0]]  # (held 1, held 0, 3)
            ends = starts if ends is None else ends
            moved = (ends[1] - ends[0]) - (starts[1] - starts[0])
            apart = np.maximum(np.linalg.norm(now, axis=2), np.linalg.norm(now + moved, axis=2))
            along = np.array([self.cloth.geodesic(w) for w in stacks[1]])[:, stacks[0]]
            tearing = apart > (1.0 + HELD_STRETCH) * along
            stacks = [stacks[0][~tearing.any(axis=0) | (stacks[0] == vertices[0])],
                      stacks[1][~tearing.any(axis=1) | (stacks[1] == vertices[1])]]
        for gripper, (held, start) in enumerate(zip(stacks, starts)):
            self.cloth.pin(held, gripper, start)

    def _move(self, targets: list[np.ndarray], duration: float, arc_lift: float = 0.0) -> None:
        """Move the grippers to ``targets`` along a smooth (cosine) profile, raised by
        ``arc_lift`` at the middle of the way (0: a straight line)."""
        start = self.cloth.grippers.copy()
        goal = start.copy()
        for i, target in enumerate(targets):
            goal[i] = target
        frames = max(int(round(duration / self.cloth.config.frame_dt)), 1)
        for f in range(1, frames + 1):
            s = 0.5 - 0.5 * np.cos(np.pi * f / frames)
            self.cloth.step(start + s * (goal - start) + [0.0, 0.0, arc_lift * np.sin(np.pi * s)])

    def _hold(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.cloth.config.frame_dt))):
            self.cloth.step()

    def _carry(self, picks: list[np.ndarray], places: list[np.ndarray], lift: float) -> None:
        """Carry the grasped points to ``places`` along an arc ``lift`` high at its middle,
        release and settle (grasp already done). An arc, not up-over-down, so a fold's gripper
        stays within the cloth's reach of the fold line and does not drag the rest along."""
        distance = max(np.linalg.norm(q[:2] - p[:2]) for p, q in zip(picks, places))
        self._move([self._release_point(gripper, q) for gripper, q in enumerate(places)],
                   duration=max(CARRY_SECONDS_PER_M * distance, MIN_CARRY_SECONDS), arc_lift=lift)
        self._land()

    def _release_point(self, gripper: int, place: np.ndarray) -> np.ndarray:
        """Where the gripper opens over ``place``: PLACE_HEIGHT above the table, or higher where
        cloth already lies there, so the cloth it holds comes to rest a layer above that pile
        (as a rig that reads the depth under its gripper would) instead of being pressed into
        it. At a fixed height, fold2 pushed the hem's layers through the four layers of the
        folded collar half: 6-12 crossings on flat shirts folded by the expert, 0-5 now."""
        held = self.cloth.pin_gripper == gripper
        below_gripper = max(-float(self.cloth.pin_offset[held, 2].min()), 0.0) if held.any() else 0.0
        others = np.ones(self.mesh.n_vertices, dtype=bool)
        others[self.cloth.pin_vertex] = False
        near = others & (np.linalg.norm(self.cloth.x[:, :2] - place[:2], axis=1) < 2 * GRIPPER_RADIUS)
        pile = float(self.cloth.x[near, 2].max()) if near.any() else 0.0
        return np.array([place[0], place[1], max(PLACE_HEIGHT, pile + LAYER_GAP + below_gripper)])

    def _pick_place(self, picks: list[np.ndarray], places: list[np.ndarray], lift: float) -> None:
        for q in places:
            if self._arm_for(q) is None:
                raise GraspError(f"place point out of reach: {np.round(q, 3).tolist()}")
        vertices, starts = self._grasp_points(picks)
        places = self._until_taut(vertices, places)
        self._grasp_vertices(vertices, starts, places)
        self._carry(starts, places, lift)

    def _until_taut(self, vertices: list[int], places: list[np.ndarray]) -> list[np.ndarray]:
        """``places``, or with two grippers asked to end farther apart than the cloth between
        their vertices is long, the places drawn in towards their middle until it is taut: a
        force-limited arm stops there, as a fling stretches no wider than the cloth. Asked for
        more, the cloth's tethers fought the grippers and the shirt blew up (an expert pull of
        a long sleeve's two sides 1.21 m apart, 0.98 m along the cloth: 7977 crossings)."""
        if len(vertices) < 2:
            return places
        length = float(self.cloth.geodesic(vertices[0])[vertices[1]])
        apart = float(np.linalg.norm(places[1] - places[0]))
        if apart <= length:
            return places
        middle = 0.5 * (places[0] + places[1])
        return [middle + (q - middle) * (length / apart) for q in places]

    def _fling(self, p1: np.ndarray, p2: np.ndarray) -> None:
        (a, b), starts = self._grasp_points([p1, p2])
        # stretch to the grasp points' flat distance (a force-limited real rig does the same), and
        # never wider than the cloth between them
        flat = np.linalg.norm(self.mesh.rest_2d[a] - self.mesh.rest_2d[b])
        width = float(min(np.clip(flat, 0.15, MAX_FLING_WIDTH), self.cloth.geodesic(a)[b]))
        left_first = starts[0][0] <= starts[1][0]
        sign = np.array([-1.0, 1.0]) if left_first else np.array([1.0, -1.0])

        def pose(y: float, z: float) -> list[np.ndarray]:
            return [np.array([sign[i] * width / 2, y, z]) for i in range(2)]

        self._grasp_vertices([a, b], starts, pose(FLING_LINE_Y, FLING_HEIGHT))  # then apart as wide
        self._move(pose(FLING_LINE_Y, FLING_HEIGHT), duration=0.9)
        self._hold(0.3)
        self._move(pose(FLING_LINE_Y + 0.3, FLING_HEIGHT + 0.1), duration=0.3)
        with self.cloth.substepping(self.cloth.config.landing_substeps):
            self._move(pose(FLING_LINE_Y - 0.15, 0.05), duration=0.7)
        self._land()

    def _land(self) -> None:
        """Release and let the cloth settle, with the finer substeps of cloth landing on itself,
        then (with ``recovery`` on) undo what passed through itself on the way (``recover``):
        every primitive (and the corner crumple) ends here, so the next one starts from a garment
        with no sheet through another."""
        with self.cloth.substepping(self.cloth.config.landing_substeps):
            self.cloth.release()
            self.cloth.settle(max_seconds=1.5)
            self._recover_if_on()

    def _recover_if_on(self) -> None:
        if self.recovery:
            self.recover()


def _check_point(point: np.ndarray) -> None:
    if np.shape(point) != (3,) or not np.all(np.isfinite(point)):
        raise ValueError(f"a point must be a finite world-frame xyz of shape (3,), got {point!r}")


def _pairs(p1, q1, p2, q2) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if (p2 is None) != (q2 is None):
        raise ValueError("give both p2 and q2, or neither")
    picks = [np.asarray(p1, dtype=float)] + ([] if p2 is None else [np.asarray(p2, dtype=float)])
    places = [np.asarray(q1, dtype=float)] + ([] if q2 is None else [np.asarray(q2, dtype=float)])
    return picks, places
