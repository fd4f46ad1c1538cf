"""A scripted expert that acts from ground truth, as a careful person would.

Unfolding: fling the two visible points nearest (in NOCS) to the shoulders, or to another
semantic pair when the shoulders are hidden; once the collar half lies flat, pull what is still
out of place (a tucked long sleeve) to where it belongs by pick-and-place. Once smoothed
(coverage >= 0.8): fold1 (both sleeves onto the body) and fold2 (fold in half) per the paper's
folding rules. When a point is out of reach it drags the garment towards the robots first,
along the lines from the points to the arm bases. Its records are stage-1 demonstrations;
``fling_pair_score`` is the simulated annotator's oracle for comparing two fling pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_worker.rig import Frame, execute  # runs an ExpertAction too (action_type, points in the store's order)
from robot_worker.sim.garment import (
    GarmentMesh,
    GarmentTemplate,
    template_to_world,
)
from robot_worker.sim.metrics import Metrics, fixed_half, robust_rigid
from robot_worker.sim.rig import (
    ARM_BASES,
    GRIPPER_RADIUS,
    PLACE_HEIGHT,
    REACH,
    Outcome,
    SimRig,
)
from store.enums import ActionType

SMOOTH_COVERAGE = 0.8
MAX_UNFOLD_STEPS = 8
FOLD_TRIES = 2  # a fold that did not take (a sleeve sprang back) is folded again once, then left
FLING_PAIRS = (("right_shoulder", "left_shoulder"), ("right_hem", "left_hem"), ("right_cuff", "left_cuff"))
SHOULDER_NOCS_TOLERANCE = 0.12  # beyond this the shoulders count as hidden
# fold lines (fractions): fold1 folds each sleeve along the body's side, and no cuff is laid
# nearer the centre than this (of the half width); fold picks and places keep this far (of
# width / length) from the body edges
FOLD1_CENTRE_GAP = 0.3
FOLD_EDGE_INSET = 0.06
# pull: when the collar half of the body lies flat (mean rigid-fit residual under this, of
# sqrt(area)) and a visible point lies farther than PULL_DISTANCE (m) from its place by that
# fit, the expert pulls it there (pick-and-place) rather than flinging again
BODY_FLAT_RESIDUAL = 0.05
PULL_DISTANCE = 0.12
UNFOLDING = (ActionType.fling, ActionType.drag, ActionType.pick_and_place)


@dataclass(frozen=True)
class ExpertAction:
    """``points`` (K, 3) world frame in the store's order (``store.payloads.POINT_COUNTS``):
    fling [left, right]; pick_and_place, fold1, fold2 and drag [left pick, right pick, left place,
    right place], left being the arm at smaller x (``ARM_BASES[0]``); done: empty.
    ``pick_nocs`` (P, 3) ground-truth NOCS of the pick points, in the same order."""

    action_type: ActionType
    points: np.ndarray
    pick_nocs: np.ndarray


@dataclass(frozen=True)
class StepRecord:
    observation: Frame
    action: ExpertAction
    outcome: Outcome | None  # None for done
    before: Metrics
    after: Metrics


def fling_pair_score(mesh: GarmentMesh, nocs_1: np.ndarray, nocs_2: np.ndarray) -> float:
    """Oracle quality of a fling pair from the ground-truth NOCS of its two grasps: how far apart
    across the garment they are (the NOCS x distance, 0 to 1; higher is better). A fling stretches
    the garment between its grasps, so the wider across it is held, the more of it opens; in
    rollouts, closeness to the shoulders or to other semantic pairs, and how high up the grasps
    are, ranked the outcomes worse than this width alone.

    What it is good for: ranking fling pairs of one state, for comparison labels and choices,
    where rollouts are too slow. ``bench/oracle_agreement.py`` flings each pair from the same
    crumpled state. It was picked among a dozen formulas on states 0-5 (``--states 6 --pairs 8``),
    where it then tracked the coverage reached at 0.59 / 0.63 (short / long sleeve; the shoulder
    distance it replaced: 0.29 / 0.24). Since the crumple runs finer substeps those states differ;
    measured again there: 0.50 / 0.48, 0.68 / 0.69 of the comparisons whose coverages differ by
    more than 0.02 in the right order. On states 6-10, which it was not picked on
    (``--states 5 --pairs 8 --first-state 6 --ceiling``): 0.48 / 0.40, pairwise 0.66 / 0.68; on
    states 11-20, 0.42 / 0.32, pairwise 0.68 / 0.64, before every fling ended with the untangling
    pass, and 0.47 / 0.32, pairwise 0.69 / 0.65, with it; judged by the mean of three rollouts
    (``--repeats 3``, as ``robot_worker.sim.coarse`` explains), 0.48 / 0.32. So about one label
    in three disagrees with the physics, far from the 0.8 aimed at.

    The physics itself allows far more: the same pairs flung again with each grasp 1-2 cm off
    ranked like the first rollouts at 0.88 / 0.87 (0.91 / 0.91 of comparisons), and at 0.85 /
    0.85 (0.89 / 0.87) with the untangling pass ending every fling. The shortfall is
    this score's, which knows nothing of the state (a knotted shirt opens badly whatever the
    pair). The pair's other NOCS coordinates do not make up for it: of 16 variants adding the
    grasps' height on the garment, their lengthwise spread, their asymmetry or their layers, the
    best on states 0-5 (0.52 / 0.63) scored 0.31 / 0.30 on states 6-10, and none beat the width
    alone in both categories on both sets of states.

    So it is good for a cheap, rough preference (a wide grasp over a narrow one), not for labels
    that stand for the physics: where a label must be right, roll the pairs out, on the garment or
    on its coarse twins (``robot_worker.sim.coarse``, which know the state). ``mesh`` is unused;
    it keeps the callers' signature."""
    del mesh
    return float(abs(float(np.asarray(nocs_1)[0]) - float(np.asarray(nocs_2)[0])))


def _nearest_visible(obs: Frame, nocs_xy: np.ndarray) -> int:
    """Index of the observed point whose NOCS (x, y) is nearest to ``nocs_xy``."""
    return int(np.argmin(np.linalg.norm(obs.points_nocs[:, :2] - nocs_xy, axis=1)))


def _pick(obs: Frame, targets_nocs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    idx = [_nearest_visible(obs, t) for t in targets_nocs]
    return obs.points_xyz[idx].astype(np.float64), obs.points_nocs[idx]


def _template_nocs(template: GarmentTemplate, point_2d: np.ndarray) -> np.ndarray:
    mins, maxs = template.outline.min(axis=0), template.outline.max(axis=0)
    return (np.asarray(point_2d) - mins) / (maxs - mins)


def _fling(rig: SimRig, obs: Frame) -> ExpertAction:
    kp = rig.mesh.keypoints
    best = None
    for names in FLING_PAIRS:
        targets = [rig.mesh.nocs[kp[n], :2] for n in names]
        idx = [_nearest_visible(obs, t) for t in targets]
        error = sum(np.linalg.norm(obs.points_nocs[i, :2] - t) for i, t in zip(idx, targets))
        far_enough = np.linalg.norm(obs.points_xyz[idx[0]] - obs.points_xyz[idx[1]]) > 0.1
        if far_enough and (best is None or error < best[0]):
            best = (error, idx)
        if far_enough and names == FLING_PAIRS[0] and error < 2 * SHOULDER_NOCS_TOLERANCE:
            break  # shoulders visible: a person would take them
    if best is None:
        idx = [int(np.argmin(obs.points_xyz[:, 0])), int(np.argmax(obs.points_xyz[:, 0]))]
    else:
        idx = best[1]
    idx = sorted(idx, key=lambda i: obs.points_xyz[i, 0])  # left arm's grasp first
    return ExpertAction(ActionType.fling, obs.points_xyz[idx].astype(np.float64), obs.points_nocs[idx])


def _fold1_places(t: GarmentTemplate) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Fold1 in the template frame: each cuff (pick) is laid over the body (place) by folding
    its sleeve along the vertical line of the body's side. The cuff goes to its mirror
    image across that line; a sleeve too long for that (long sleeves) swings down instead, so
    the cuff stays on its own half of the body at the same distance from the hinge and the
    sleeve lies flat rather than bunched."""
    line = 0.5 * t.body_width
    nearest = 0.5 * t.body_width * FOLD1_CENTRE_GAP  # closest a cuff may come to the centre line
    hinge = np.array([line, t.body_length - t.shoulder_drop])
    picks, places = [], []
    for name in ("right_cuff", "left_cuff"):
        cuff = t.keypoints_2d()[name]
        side = np.sign(cuff[0])
        folded = np.array([2 * line - abs(cuff[0]), cuff[1]])
        if folded[0] < nearest:
            reach = np.linalg.norm(np.array([abs(cuff[0]), cuff[1]]) - hinge)
            drop = np.sqrt(max(reach ** 2 - (line - nearest) ** 2, 0.0))
            folded = np.array([nearest, max(hinge[1] - drop, FOLD_EDGE_INSET * t.body_length)])
        picks.append(cuff)
        places.append(folded * [side, 1.0])
    return picks, places


def _fold2_places(t: GarmentTemplate) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Fold2 in the template frame: the two hem corners (a little inside) are laid on their
    mirror images across the body's middle line, folding the shirt in half hem to collar."""
    inset_x, inset_y = FOLD_EDGE_INSET * t.body_width, FOLD_EDGE_INSET * t.body_length
    picks = [np.array([side * (0.5 * t.body_width - inset_x), inset_y]) for side in (-1.0, 1.0)]
    places = [np.array([p[0], t.body_length - p[1]]) for p in picks]
    return picks, places


def _body_fit(rig: SimRig) -> tuple[float, np.ndarray, np.ndarray, float]:
    """(mean residual m, rot (2, 2), trans (2,), flip): the rigid fit canonical world -> current
    world (x, y) of the collar half of the body, which the folds leave in place. A garment lying
    back up fits its mirror image better: then flip is -1 and left and right swap."""
    mesh = rig.mesh
    anchor = fixed_half(mesh)
    scale = float(np.sqrt(mesh.area))
    fits = []
    for source, flip in ((mesh.canonical[anchor, :2], 1.0), (mesh.canonical[mesh.mirror[anchor], :2], -1.0)):
        rot, trans = robust_rigid(source, rig.positions[anchor, :2], scale)
        residual = float(np.linalg.norm(source @ rot.T + trans - rig.positions[anchor, :2], axis=1).mean())
        fits.append((residual, rot, trans, flip))
    return min(fits, key=lambda fit: fit[0])


def _pull(rig: SimRig, obs: Frame) -> ExpertAction | None:
    """Pick-and-place that pulls the worst-placed part of each side of the garment to where it
    belongs beside the collar half, or None when the collar half is not flat (fling instead) or
    everything seen lies near its place.

    Long sleeves often land tucked along or under the body after a shoulder fling, and the same
    fling repeated lays them the same way; a person would reach for the sleeve and pull it out.
    Each side's pick is its visible point farthest from its place, among those where the cloth
    is a single stack (no vertex from elsewhere on the garment within the gripper's radius, so
    the gripper does not take what lies below along); it is placed where the fit puts it."""
    mesh = rig.mesh
    residual, rot, trans, flip = _body_fit(rig)
    if residual > BODY_FLAT_RESIDUAL * np.sqrt(mesh.area):
        return None
    source = mesh.canonical if flip > 0 else mesh.canonical[mesh.mirror]
    home = source[:, :2] @ rot.T + trans  # (V, 2) where each vertex belongs
    seen = obs.points_vertex  # (N,)
    off = np.linalg.norm(obs.points_xyz[:, :2] - home[seen], axis=1)  # (N,)
    vertices = np.unique(seen)
    near = np.linalg.norm(rig.positions[vertices, None] - rig.positions[None], axis=2) < GRIPPER_RADIUS  # (S, V)
    foreign = np.linalg.norm(mesh.rest_2d[vertices, None] - mesh.rest_2d[None], axis=2) > 3 * GRIPPER_RADIUS
    single = np.isin(seen, vertices[~(near & foreign).any(axis=1)])  # (N,)
    picks, places, nocs = [], [], []
    for side in (mesh.rest_2d[seen, 0] < 0, mesh.rest_2d[seen, 0] >= 0):
        candidates = np.flatnonzero(side & single)
        if len(candidates) == 0:
            return None
        i = int(candidates[np.argmax(off[candidates])])
        picks.append(obs.points_xyz[i].astype(np.float64))
        places.append(np.array([*home[seen[i]], PLACE_HEIGHT]))
        nocs.append(obs.points_nocs[i])
    if max(np.linalg.norm(p[:2] - q[:2]) for p, q in zip(picks, places)) < PULL_DISTANCE:
        return None
    return _two_arm(ActionType.pick_and_place, picks, places, nocs)


def _two_arm(action: ActionType, picks: list[np.ndarray], places: list[np.ndarray],
             nocs: list[np.ndarray]) -> ExpertAction:
    """An action of two (pick, place) pairs in the store's order: the pick at smaller x is the
    left arm's, and points are [left pick, right pick, left place, right place]."""
    order = sorted(range(2), key=lambda k: picks[k][0])
    points = [picks[k] for k in order] + [places[k] for k in order]
    return ExpertAction(action, np.array(points, dtype=np.float64), np.array([nocs[k] for k in order]))


def _fold_targets(rig: SimRig, action: ActionType) -> tuple[list[np.ndarray], np.ndarray]:
    """Pick spots as NOCS (x, y) and place points (2, 3) in the world for fold1 or fold2."""
    t = rig.template
    picks, places = _fold1_places(t) if action is ActionType.fold1 else _fold2_places(t)
    _, rot, trans, flip = _body_fit(rig)
    places = np.array(places)
    places[:, 0] *= flip
    world = template_to_world(places, t) @ rot.T + trans
    return [_template_nocs(t, p) for p in picks], np.column_stack([world, np.full(len(world), PLACE_HEIGHT)])


def _fold(rig: SimRig, obs: Frame, action: ActionType) -> ExpertAction:
    pick_nocs, places = _fold_targets(rig, action)
    picks, nocs = _pick(obs, pick_nocs)
    return _two_arm(action, list(picks), list(places), list(nocs))


def _drag_if_needed(rig: SimRig, obs: Frame, action: ExpertAction) -> ExpertAction:
    """Replace an action whose points are out of reach by a drag towards the robots."""
    points = action.points
    shortfall = max(float(np.min(np.linalg.norm(ARM_BASES[:, :2] - p[:2], axis=1))) - REACH for p in points)
    if shortfall <= 0:
        return action
    picks = points[:2]  # every action's first two points are its (left, right) grasps
    shift = min(shortfall + 0.1, 0.5)
    starts, ends, drag_nocs = [], [], []
    for pick in picks:
        base = ARM_BASES[int(np.argmin(np.linalg.norm(ARM_BASES[:, :2] - pick[:2], axis=1)))]
        direction = (base - pick)[:2] / np.linalg.norm((base - pick)[:2])
        # grasp on the line to the base, where the arm can reach
        reach_gap = max(np.linalg.norm((base - pick)[:2]) - (REACH - 0.05), 0.0)
        spot = pick[:2] + direction * reach_gap
        i = int(np.argmin(np.linalg.norm(obs.points_xyz[:, :2] - spot, axis=1)))
        start = obs.points_xyz[i].astype(np.float64)
        starts.append(start)
        ends.append(np.array([*(start[:2] + direction * shift), PLACE_HEIGHT]))
        drag_nocs.append(obs.points_nocs[i])
    return _two_arm(ActionType.drag, starts, ends, drag_nocs)


def fold_action(rig: SimRig, obs: Frame, action: ActionType) -> ExpertAction:
    """The expert's fold1 or fold2 now, dragging the garment into reach first when needed (the
    robot worker asks for it once its state machine has moved on to that fold)."""
    return _drag_if_needed(rig, obs, _fold(rig, obs, action))


def expert_action(rig: SimRig, obs: Frame, folds_done: int) -> ExpertAction:
    """The expert's next action given how many folds (0, 1, 2) are already done."""
    if folds_done >= 2:
        return ExpertAction(ActionType.done, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.float32))
    if folds_done == 1:
        return fold_action(rig, obs, ActionType.fold2)
    if rig.metrics().coverage >= SMOOTH_COVERAGE:
        return fold_action(rig, obs, ActionType.fold1)
    return _drag_if_needed(rig, obs, _pull(rig, obs) or _fling(rig, obs))


def run_expert_episode(rig: SimRig, max_steps: int = 12, smooth_by: int = MAX_UNFOLD_STEPS) -> list[StepRecord]:
    """From the rig's current state, act until done or ``max_steps``; after ``smooth_by``
    unfolding steps the expert folds whatever the coverage (a person would not fling forever).
    A fold counts as done once its check passes, or after FOLD_TRIES tries: a person who sees a
    sleeve spring back off the body folds it again rather than folding the shirt in half."""
    records: list[StepRecord] = []
    folds_done, unfold_steps, fold_tries = 0, 0, 0
    for _ in range(max_steps):
        obs = rig.observe()
        before = rig.metrics()
        action = expert_action(rig, obs, folds_done)
        if folds_done == 0 and unfold_steps >= smooth_by and action.action_type in UNFOLDING:
            action = fold_action(rig, obs, ActionType.fold1)
        outcome = execute(rig, action)
        after = rig.metrics() if outcome is not None else before
        records.append(StepRecord(obs, action, outcome, before, after))
        if action.action_type is ActionType.done:
            break
        if action.action_type in (ActionType.fold1, ActionType.fold2) and outcome is not None and outcome.ok:
            fold_tries += 1
            if getattr(after, action.action_type.value) or fold_tries >= FOLD_TRIES:
                folds_done, fold_tries = folds_done + 1, 0
        elif action.action_type in UNFOLDING:
            unfold_steps += 1
    return records
