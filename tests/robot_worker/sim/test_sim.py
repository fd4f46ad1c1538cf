"""Simulator checks by invariants and hand-computed cases (see issue 3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from foldloop.cli import main
from robot_worker.sim.camera import Camera, render
from robot_worker.sim.cloth import ClothConfig
from robot_worker.sim.expert import execute, expert_action, fling_pair_score, fold_action
from robot_worker.sim.crossings import count_crossings, crossing_pairs
from robot_worker.sim.garment import (
    BACK,
    BODY,
    FRONT,
    LAYER_GAP,
    SEAM,
    SLEEVE,
    GarmentTemplate,
    garment_set,
    template_to_world,
)
from robot_worker.sim.metrics import canonical_distances, coverage, fold_states, iou
from robot_worker.sim import rig as rig_module
from robot_worker.sim.rig import GRIPPER_RADIUS, HELD_STRETCH, SimRig
from store.enums import ActionType


def coarse(category: str = "short_sleeve", index: int = 0) -> GarmentTemplate:
    """A small mesh (~3.5 cm grid) so physics tests stay fast."""
    template = garment_set(category, "train", index + 1)[index]
    return dataclasses.replace(template, spacing=0.035)


def rested_figure(rig: SimRig) -> int:
    """The crossings figure on a rig made with ``recovery=False`` (after a rest, before any
    recovery step: ``SimRig.rested_crossings``), then the recovery step the rig skipped, so the
    test goes on from the state a worker's rig would be in."""
    count = rig.rested_crossings()
    rig.recover()
    return count


def test_params_round_trip_and_validation():
    template = garment_set("long_sleeve", "test", 1, seed=3)[0]
    assert GarmentTemplate.from_params(template.params) == template
    with pytest.raises(ValueError, match="unknown"):
        GarmentTemplate.from_params({**template.params, "colour": 1.0})
    with pytest.raises(ValueError, match="neck"):
        GarmentTemplate.from_params({**template.params, "neck_width": 5.0})


def test_train_and_test_garments_differ_and_are_seeded():
    train = garment_set("short_sleeve", "train", 3)
    assert train == garment_set("short_sleeve", "train", 3)
    assert not {t.body_width for t in train} & {t.body_width for t in garment_set("short_sleeve", "test", 3)}


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_mesh_nocs_mirror_and_keypoints(category):
    mesh = garment_set(category, "train", 1)[0].mesh()
    assert 1500 < mesh.n_vertices < 2300
    assert mesh.nocs.min() >= 0 and mesh.nocs.max() <= 1
    assert np.array_equal(mesh.mirror[mesh.mirror], np.arange(mesh.n_vertices))
    np.testing.assert_allclose(mesh.rest_2d[mesh.mirror, 0], -mesh.rest_2d[:, 0], atol=1e-12)
    right, left = mesh.rest_2d[mesh.keypoints["right_shoulder"]], mesh.rest_2d[mesh.keypoints["left_shoulder"]]
    assert right[0] < 0 < left[0] and abs(right[1] - left[1]) < 1e-9


def test_metrics_identity_and_rotation():
    template = coarse()
    mesh = template.mesh()
    camera = Camera()
    canonical_mask = render(mesh.canonical, mesh.faces, camera).mask
    assert canonical_distances(mesh.canonical, mesh) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert coverage(canonical_mask, canonical_mask) == 1.0 and iou(canonical_mask, canonical_mask) == 1.0
    c, s = np.cos(0.5), np.sin(0.5)
    rotated = mesh.canonical.copy()
    rotated[:, :2] = rotated[:, :2] @ np.array([[c, s], [-s, c]]) + [0.1, 0.0]
    d_canon, d_align = canonical_distances(rotated, mesh)
    assert d_canon < 1e-6 and d_align > 0.1
    # turning the garment over (its mirror image) is as canonical as front up
    assert canonical_distances(mesh.canonical[mesh.mirror] * [-1, 1, 1], mesh)[0] < 1e-6
    rotated_mask = render(rotated, mesh.faces, camera).mask
    assert coverage(rotated_mask, canonical_mask) == pytest.approx(1.0, abs=0.02)
    assert iou(rotated_mask, canonical_mask) < 0.9


def test_renderer_matches_open3d_ray_casting():
    import open3d as o3d  # a hard dependency (pyproject): a missing one must fail, not skip

    mesh = coarse("long_sleeve").mesh()
    vertices = mesh.canonical.copy()
    vertices[:, 2] += 0.2 * np.sin(3 * vertices[:, 0]) ** 2  # not flat, so depth varies
    camera = Camera()
    ours = render(vertices, mesh.faces, camera)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    v, u = np.mgrid[0:camera.height_px, 0:camera.width]
    k = camera.intrinsics
    directions = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0], (v + 0.5 - k[1, 2]) / k[1, 1], np.ones_like(u, float)], -1)
    world_dirs = directions @ camera.extrinsics[:3, :3].T
    origins = np.broadcast_to(camera.extrinsics[:3, 3], world_dirs.shape)
    rays = np.concatenate([origins, world_dirs], -1).reshape(-1, 6).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(v.shape)
    hit = np.isfinite(t_hit)
    assert (hit != ours.mask).mean() < 1e-4  # at most a pixel centre exactly on an edge may differ
    both = hit & ours.mask
    np.testing.assert_allclose(ours.depth[both], t_hit[both], rtol=0, atol=2e-6)


def test_fling_pair_score_prefers_pairs_across_the_garment():
    """Rollouts from one state open a shirt by its hem corners about as well as by its shoulders,
    and by two points of one sleeve worst (bench/oracle_agreement.py); so does the score, and a
    shirt turned over (NOCS x -> 1 - x) scores alike. It used to rank the hems below one sleeve."""
    mesh = coarse().mesh()
    nocs = {name: mesh.nocs[vertex] for name, vertex in mesh.keypoints.items()}
    shoulders = fling_pair_score(mesh, nocs["left_shoulder"], nocs["right_shoulder"])
    one_sleeve = fling_pair_score(mesh, nocs["right_cuff"], nocs["right_shoulder"])
    assert min(shoulders, fling_pair_score(mesh, nocs["left_hem"], nocs["right_hem"])) > one_sleeve + 0.2
    turned = [np.array([1.0, 0.0, 1.0]) - nocs[n] * [1, -1, 1] for n in ("left_shoulder", "right_shoulder")]
    assert fling_pair_score(mesh, *turned) == pytest.approx(shoulders)


def test_grasp_failures_and_observation():
    rig = SimRig(coarse(), seed=0)
    miss = rig.fling(np.array([-0.3, -0.7, 0.0]), np.array([0.3, -0.7, 0.0]))
    assert not miss.ok and "not on the cloth" in miss.reason
    far = rig.pick_and_place(np.array([0.0, 3.0, 0.0]), np.array([0.0, 0.0, 0.0]))
    assert not far.ok and "out of reach" in far.reason
    with pytest.raises(ValueError, match="shape"):
        rig.fling(np.zeros(2), np.zeros(3))
    obs = rig.observe()
    assert obs.rgb.shape == (480, 640, 3) and obs.depth.dtype == np.float32
    n = len(obs.points_xyz)
    assert n == obs.mask.sum() and obs.points_nocs.shape == (n, 3) and obs.points_vertex.shape == (n,)
    # back-projected points lie on the flat garment, near the vertex they claim to see
    assert np.abs(obs.points_xyz[:, 2]).max() < 0.02
    gap = np.linalg.norm(obs.points_xyz - rig.positions[obs.points_vertex], axis=1)
    assert np.percentile(gap, 99) < rig.template.spacing



def test_a_gripper_lets_go_of_cloth_the_other_gripper_would_tear():
    """A gripper closes on every layer under it, but the left cuff laid on the right shoulder
    stays out of the right gripper when the left hand holds the left shoulder: pulling the
    hands apart would stretch the sleeve between them far past its length."""
    rig = SimRig(coarse("long_sleeve"), seed=0)
    mesh, x = rig.mesh, rig.positions.copy()
    kp = mesh.keypoints
    cuff = np.flatnonzero(np.linalg.norm(mesh.rest_2d - mesh.rest_2d[kp["left_cuff"]], axis=1) < 0.03)
    x[cuff] = x[kp["right_shoulder"]] + [0.0, 0.0, 0.012]
    rig.cloth.set_state(x)
    rig._grasp_vertices(*rig._grasp_points([x[kp["right_shoulder"]], x[kp["left_shoulder"]]]))
    held_right = rig.cloth.pin_vertex[rig.cloth.pin_gripper == 0]
    assert kp["right_shoulder"] in held_right
    assert not np.isin(cuff, held_right).any()

def _held_pairs_stretched(rig: SimRig, starts: list[np.ndarray], ends: list[np.ndarray]) -> float:
    """The most any held pair (one vertex in each grip) lies apart, at the start or the end of a
    move of the grippers from ``starts`` to ``ends``, for the length of cloth between them along
    the garment (1: taut). Held vertices translate with their gripper."""
    x, cloth = rig.positions, rig.cloth
    held = [cloth.pin_vertex[cloth.pin_gripper == g] for g in (0, 1)]
    worst = -np.inf
    for u in held[0]:
        for w in held[1]:
            now = x[w] - x[u]
            end = now + (ends[1] - ends[0]) - (starts[1] - starts[0])
            worst = max(worst, max(np.linalg.norm(now), np.linalg.norm(end)) / cloth.geodesic(u)[w])
    return worst


def test_two_grippers_on_one_cuff_do_not_both_hold_the_seam_below():
    """The right cuff bunched along the body's right side seam, both grippers on the cuff: each
    also closes on the seam under it, and a fling pulls the grippers as far apart as the cuff
    between them is long (up to 15 cm), farther than the seam between the two spots. Guarded by
    distances to the two grasped vertices only, both grippers held the seam (in the issue's
    fling one edge stayed 4.5x stretched); now nothing held by one gripper is pulled farther
    from anything the other holds than the cloth between them is long."""
    rig = SimRig(coarse("short_sleeve"), seed=0)
    mesh, x = rig.mesh, rig.positions.copy()
    t = mesh.template
    side = np.flatnonzero((mesh.layer == SEAM) & (mesh.part == BODY) & (mesh.rest_2d[:, 0] < 0)
                          & (mesh.rest_2d[:, 1] < t.body_length - t.shoulder_drop - t.sleeve_width))
    cuff = np.flatnonzero(np.linalg.norm(mesh.rest_2d - mesh.rest_2d[mesh.keypoints["right_cuff"]], axis=1)
                          < 0.6 * t.cuff_width)
    # bunch the cuff onto three seam vertices (7 cm), in its order across the cuff, 1.2 cm above
    across = np.argsort(np.argsort(mesh.rest_2d[cuff, 1]))
    seam = side[np.argsort(mesh.rest_2d[side, 1])][:3]
    x[cuff] = x[seam[across * len(seam) // len(cuff)]] + [0.0, 0.0, 0.012]
    rig.cloth.set_state(x)
    grasped = cuff[np.argsort(x[cuff, 1])[[0, -1]]]
    starts = [x[v].copy() for v in grasped]
    assert np.linalg.norm(starts[0] - starts[1]) > 0.05
    reach = [np.flatnonzero(np.linalg.norm(x - x[v], axis=1) < GRIPPER_RADIUS) for v in grasped]
    assert all(np.isin(seam, r).any() for r in reach)  # each gripper's radius takes in some seam
    spread = min(0.15, rig.cloth.geodesic(grasped[0])[grasped[1]])  # as wide as a fling stretches them
    line = (starts[1] - starts[0]) / np.linalg.norm(starts[1] - starts[0])
    ends = [starts[0], starts[0] + spread * line]
    rig._grasp_vertices(list(grasped), starts, ends)
    held = [rig.cloth.pin_vertex[rig.cloth.pin_gripper == g] for g in (0, 1)]
    assert all(v in h for v, h in zip(grasped, held))
    assert not all(np.isin(seam, h).any() for h in held)
    assert _held_pairs_stretched(rig, starts, ends) <= 1 + HELD_STRETCH


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_a_pull_wider_than_the_cloth_stops_where_it_is_taut(category):
    """Two hem corners of a flat shirt pulled half as far apart again as the hem is long: the
    arms stop where the hem is taut and the shirt lies as it was. Carried to the places as
    asked, the cloth's tethers fought the grippers (edges 27-43 % stretched) and the shirt blew
    up (334-437 crossings, the hems 0.23 m apart after the release)."""
    rig = SimRig(coarse(category), seed=0, recovery=False)
    rig.cloth.set_state(rig.mesh.canonical.copy())
    hems = [rig.mesh.keypoints[name] for name in ("right_hem", "left_hem")]
    picks = [rig.positions[v].copy() for v in hems]
    middle = 0.5 * (picks[0] + picks[1])
    places = [np.array([*(middle + 1.5 * (p - middle))[:2], 0.02]) for p in picks]
    assert rig.pick_and_place(picks[0], places[0], picks[1], places[1]).ok
    length = rig.cloth.geodesic(hems[0])[hems[1]]
    assert np.linalg.norm(rig.positions[hems[0]] - rig.positions[hems[1]]) > 0.9 * length
    assert rig.cloth.edge_strain().max() < 0.15
    assert rig.rested_crossings() <= 5


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_a_fold_holds_every_layer_under_each_gripper(category):
    """Grippers on the two cuffs of a flat shirt, carried in over the body as fold1 does: the
    move brings them nearer, so nothing either holds is pulled, and each keeps the whole stack
    under it. The guard by distance along the garment (nothing held nearer to the other grip
    than the two cuffs are) left each short-sleeve gripper its own vertex, of 4 (the long
    sleeve's stacks it left whole). On the real grid: on a coarse one each stack is the two
    layers' vertices at the cuff alone."""
    rig = SimRig(garment_set(category, "train", 1)[0], seed=0)
    kp, x = rig.mesh.keypoints, rig.positions
    cuffs = [kp["right_cuff"], kp["left_cuff"]]
    starts = [x[v].copy() for v in cuffs]
    ends = [s * [0.3, 1.0, 1.0] for s in starts]  # each cuff over the body, as far up the table
    rig._grasp_vertices(cuffs, starts, ends)
    for gripper, vertex in enumerate(cuffs):
        under = np.flatnonzero(np.linalg.norm(x - x[vertex], axis=1) < GRIPPER_RADIUS)
        assert len(under) > 1
        assert set(rig.cloth.pin_vertex[rig.cloth.pin_gripper == gripper]) == set(under)
    assert _held_pairs_stretched(rig, starts, ends) <= 1 + HELD_STRETCH


@pytest.mark.slow
@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_a_flat_shirt_lies_still(category):
    """A shirt laid flat on the table comes to rest and stays there. Inextensible, 6 of these 8
    trembled, and 4 of them soon threw their sleeves about at over a metre a second: the seams
    lying on the table left no room for both layers a thickness apart."""
    for index in range(4):
        rig = SimRig(garment_set(category, "train", index + 1)[index], seed=index)
        rig.cloth.set_state(rig.mesh.canonical.copy())
        fastest = 0.0
        for _ in range(60):
            before = rig.positions.copy()
            rig.cloth.step()
            speed = np.linalg.norm(rig.positions - before, axis=1) / rig.cloth.config.frame_dt
            fastest = max(fastest, float(np.percentile(speed, 99)))
        assert fastest < 0.2, (index, fastest)  # the front layer settling onto the back: ~0.1 m/s
        assert rig.cloth.settle(max_seconds=1.0) < 0.5
        assert np.abs(rig.positions[:, :2] - rig.mesh.canonical[:, :2]).max() < 0.02


@pytest.fixture(scope="module")
def coarse_crumples() -> dict[tuple[str, int], SimRig]:
    """Coarse shirts of both categories, seeds 0-2, each lifted by one point and dropped as an
    episode starts: made once for the tests that only look at these states (read, never moved)."""
    rigs = {}
    for category in ("short_sleeve", "long_sleeve"):
        for seed in range(3):
            rig = SimRig(coarse(category, index=seed), seed=seed)
            rig.reset("random_lift")
            rigs[category, seed] = rig
    return rigs


@pytest.mark.slow
def test_crumple_is_finite_bounded_and_deterministic(coarse_crumples):
    strains = []
    for rig in coarse_crumples.values():
        assert np.isfinite(rig.positions).all()
        assert np.abs(rig.positions[:, :2]).max() < 2.0 and rig.positions[:, 2].max() < 0.3
        strains.append(np.percentile(np.abs(rig.cloth.edge_strain()), 95))
    assert max(strains) < 0.1
    again = SimRig(coarse(index=2), seed=2)
    again.reset("random_lift")
    np.testing.assert_array_equal(again.positions, coarse_crumples["short_sleeve", 2].positions)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 33 item 1: the solver alone lets cloth through cloth; the untangling pass hid it and a rest brings it back")
def test_the_crumple_leaves_few_sheets_through_each_other():
    """Issue 13 item 1: every episode starts from a shirt lifted by one point and dropped onto
    itself. With a primitive's 12 substeps a falling layer crossed the layer gap in under two
    substeps and the drop left these coarse shirts with a median of 108.5 crossings (short and long
    sleeves, 3 seeds each: 100, 117, 17 and 157, 145, 27); at 36 substeps 26.5 (6, 30, 11 and
    62, 46, 23); at ``crumple_substeps`` (72) 8 (4, 14, 8 and 54, 6, 8); with the untangling
    pass after it, 0 (0, 0, 0 and 5, 0, 0). On the bench's full ~2 cm grid, 50 episodes a
    category, the median is 0 (issue 13's aim: at most 5). Those figures were taken straight
    after the pass; after 1 s of rest and before any pass (issue 33), 21 (31, 22, 14 and 79, 13,
    20), which is what the solver's own self-contact has to bring under 5."""
    crossings = []
    for category, seed in [(c, s) for c in ("short_sleeve", "long_sleeve") for s in range(3)]:  # as coarse_crumples
        rig = SimRig(coarse(category, index=seed), seed=seed, recovery=False)
        rig.reset("random_lift")
        crossings.append(rig.rested_crossings())
    assert np.median(crossings) <= 5, crossings


@pytest.fixture(scope="module")
def shoulder_flings() -> tuple[list[float], list[float], list[int]]:
    """Coverage before and after a shoulder fling of 6 crumpled coarse shirts whose shoulders the
    arms reach, and the crossings after each crumple and fling (``rested_figure``)."""
    before, after, crossings = [], [], []
    for seed in range(12):
        rig = SimRig(coarse(index=seed % 3), seed=seed, recovery=False)
        rig.reset("random_lift")
        crumpled = rested_figure(rig)
        kp = rig.mesh.keypoints
        shoulders = [rig.positions[kp[name]].copy() for name in ("right_shoulder", "left_shoulder")]
        if not all(rig.reachable(p) for p in shoulders):
            continue  # the expert would drag it closer first
        before.append(rig.metrics().coverage)
        crossings.append(crumpled)
        outcome = rig.fling(*shoulders)
        assert outcome.ok, outcome.reason
        crossings.append(rested_figure(rig))
        after.append(rig.metrics().coverage)
        if len(after) == 6:
            break
    return before, after, crossings


@pytest.mark.slow
def test_shoulder_fling_raises_mean_coverage(shoulder_flings):
    """Over 6 crumpled shirts whose shoulders the arms reach (not the issue's 20, for the time
    budget; the bench runs 50) on a coarse 3.5 cm grid."""
    before, after, _ = shoulder_flings
    assert len(after) == 6
    assert np.mean(after) > np.mean(before) + 0.2
    assert np.mean(after) > 0.75


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 33 item 1: the solver alone lets cloth through cloth; the untangling pass hid it and a rest brings it back")
def test_shoulder_flings_leave_few_sheets_through_each_other(shoulder_flings):
    """The solver keeps most sheets from passing through each other (a knotted shirt hangs as a
    lump and lands as one). Counted along the mesh, which sees one layer through the other, the
    crumples and flings of ``shoulder_flings`` left a median of 36.5 crossings before the crumple
    had its own substeps, 16 with 36 of them and a primitive's 12 for the landing, 3.5 with
    ``crumple_substeps`` and ``landing_substeps`` (issue 13's aim: at most 5 after the crumple and
    after each primitive), all straight after the untangling pass. After 1 s of rest and before
    the pass (issue 33): a median of 14 (31, 10, 22, 4, 14, 0, ...)."""
    _, _, crossings = shoulder_flings
    assert np.median(crossings) <= 5, crossings


def _sleeves_folded_over(mesh, radius: float = 0.012, under: bool = False) -> np.ndarray:
    """(V, 3) the canonical shirt with both sleeves folded onto the body along the body's sides,
    as fold1 lays them: each sleeve's two layers wrap round a cylinder of ``radius`` on the fold
    line (the outer layer round the inner one, as real cloth bends) and lie flat and turned over
    on the body beyond it, so no layer passes through another. ``under``: folded under the body
    instead (the whole state reflected in height), which looks the same from the side."""
    t = mesh.template
    line = t.body_width / 2
    s = np.abs(mesh.rest_2d[:, 0]) - line  # how far beyond the fold line, along the sleeve
    beyond = (mesh.part == SLEEVE) & (s > 0)
    middle = LAYER_GAP  # the canonical pose's mid-surface height
    offset = mesh.canonical[:, 2] - middle  # front layer +, back layer -
    theta = np.clip(s / radius, 0.0, np.pi)
    across = np.where(s < np.pi * radius, line - radius * np.sin(theta), line - (s - np.pi * radius))
    height = middle + radius - radius * np.cos(theta)
    folded_x = np.sign(mesh.rest_2d[:, 0]) * (across - offset * np.sin(theta))
    folded_z = height + offset * np.cos(theta)
    local = mesh.rest_2d.copy()
    local[beyond, 0] = folded_x[beyond]
    z = np.where(beyond, folded_z, mesh.canonical[:, 2])
    out = np.column_stack([template_to_world(local, t), z])
    if under:
        out[:, 2] = out[:, 2].max() + LAYER_GAP - out[:, 2]
    return out


@pytest.mark.slow
def test_folding_a_flat_shirt_twice_lays_cloth_on_cloth_without_crossings():
    """The expert's fold1 and fold2 of a flat short sleeve: fold2 lays the hem half onto the
    four layers of the collar half and the folded sleeves. Released at a fixed height (2 cm,
    under that pile), the grippers pressed the hem's layers through it: 11 crossings here (12
    and 6 on two more shirts). Released a layer above the cloth already there, none."""
    rig = SimRig(garment_set("short_sleeve", "train", 1)[0], seed=0, recovery=False)
    rig.cloth.set_state(rig.mesh.canonical.copy())
    rig.cloth.settle(max_seconds=1.0)
    crossings = []
    for action in (ActionType.fold1, ActionType.fold2):
        assert execute(rig, fold_action(rig, rig.observe(), action)).ok
        crossings.append(rested_figure(rig))
    assert rig.metrics().fold2
    assert max(crossings) <= 5, crossings


def test_count_crossings_sees_a_sheet_through_another():
    mesh = coarse().mesh()
    assert count_crossings(mesh.canonical, mesh) == 0
    folded = _sleeves_folded_over(mesh)
    assert count_crossings(folded, mesh) == 0  # a sleeve laid over the body is no knot
    # the right sleeve swung over the body but tilted so it passes through the body: under it
    # beside the fold line, over it farther in
    sleeve = (mesh.part == SLEEVE) & (mesh.rest_2d[:, 0] < 0)
    beyond = np.abs(mesh.rest_2d[sleeve, 0]) - mesh.template.body_width / 2
    folded[sleeve, 2] = mesh.canonical[sleeve, 2] - 0.01 + 0.2 * beyond
    assert count_crossings(folded, mesh) > 0


def _brute_force_crossings(x: np.ndarray, faces: np.ndarray, edges: np.ndarray) -> set[tuple[int, int]]:
    """Every (edge, face) pair sharing no vertex whose segment passes through the triangle, by
    testing all of them (numpy, Moller-Trumbore): what the grid search must find."""
    e, f = (a.ravel() for a in np.meshgrid(np.arange(len(edges)), np.arange(len(faces)), indexing="ij"))
    shared = (edges[e][:, :, None] == faces[f][:, None, :]).any(axis=(1, 2))
    e, f = e[~shared], f[~shared]
    p, d = x[edges[e, 0]], x[edges[e, 1]] - x[edges[e, 0]]
    a, e1, e2 = x[faces[f, 0]], x[faces[f, 1]] - x[faces[f, 0]], x[faces[f, 2]] - x[faces[f, 0]]
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tv = p - a
        u = (tv * pv).sum(axis=1) / det
        q = np.cross(tv, e1)
        v = (d * q).sum(axis=1) / det
        t = (e2 * q).sum(axis=1) / det
    hit = (np.abs(det) >= 1e-14) & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < 1)
    return set(zip(e[hit].tolist(), f[hit].tolist()))


def test_the_crossing_search_finds_what_testing_every_pair_finds():
    """The grid of edge boxes must miss no crossing: a coarse shirt shaken by 1 cm noise (its two
    layers through each other in many places), against a test of every edge with every face."""
    rig = SimRig(coarse(), seed=0)
    topology = rig.cloth.topology
    x = rig.mesh.canonical + np.random.default_rng(0).normal(0.0, 0.01, rig.mesh.canonical.shape)
    found = crossing_pairs(x, topology.faces, topology.edges, topology.adj_ptr, topology.adj, topology.cell, hops=0)
    expected = _brute_force_crossings(x, topology.faces, topology.edges)
    assert len(expected) > 100
    assert set(map(tuple, found.tolist())) == expected


def _front_disc_under_the_back(mesh, radius: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """A flat shirt with a disc of its front layer pushed under the back layer, and the disc (V,) bool."""
    centre = np.array([0.0, 0.5 * mesh.template.body_length])
    disc = (mesh.layer == FRONT) & (np.linalg.norm(mesh.rest_2d - centre, axis=1) < radius)
    pushed = mesh.canonical.copy()
    pushed[:, 2] += 0.05
    pushed[disc, 2] = pushed[mesh.layer == BACK, 2].min() - LAYER_GAP
    return pushed, disc


def test_count_crossings_sees_the_front_layer_through_the_back():
    """A 6 cm disc of the front layer pushed under the back: the two layers share their template
    position there, so only a distance along the mesh (where they meet at the seams alone)
    tells the crossing from a crease. Counted by template position, this scored 0."""
    mesh = garment_set("short_sleeve", "train", 1)[0].mesh()
    pushed, disc = _front_disc_under_the_back(mesh)
    assert disc.sum() >= 5
    assert count_crossings(pushed, mesh) > 0
    pushed[disc, 2] = pushed[mesh.layer == FRONT, 2].max() + LAYER_GAP  # the same disc pulled up: a bulge, no knot
    assert count_crossings(pushed, mesh) == 0


def test_untangling_brings_a_layer_pushed_through_the_other_back():
    """Issue 13 item 1: a patch of one sheet through another is a region the intersection curve
    encloses; the untangling pass takes it back through, to the side the rest of its sheet is
    on. The solver alone leaves most of it where it is: its contacts read the wrong side (61 of
    the 88 crossings a second later)."""
    rig = SimRig(garment_set("short_sleeve", "train", 1)[0], seed=0)
    pushed, disc = _front_disc_under_the_back(rig.mesh)
    rig.cloth.set_state(pushed)
    rig.cloth.settle(max_seconds=1.0)
    assert count_crossings(rig.positions, rig.mesh) > 40
    assert rig.cloth.untangle() >= disc.sum()
    assert count_crossings(rig.positions, rig.mesh) == 0
    back = rig.mesh.layer == BACK
    assert rig.positions[disc, 2].min() > np.median(rig.positions[back, 2])
    # held by a gripper, the disc stays put: the pass only moves free cloth
    rig.cloth.set_state(pushed)
    rig.cloth.pin(np.flatnonzero(disc), 0, pushed[disc].mean(axis=0))
    rig.cloth.untangle()
    np.testing.assert_array_equal(rig.positions[disc], pushed[disc])


@pytest.mark.slow
def test_the_untangling_pass_undoes_what_a_fling_left_through_the_cloth():
    """Issue 13 item 1, end to end: a fling of a crumpled short sleeve by two arbitrary visible
    points left 43 crossings. The pass's first stage (enclosed regions) brought that to 15; the
    rest (edges through edges, a seam through the body beside it) only the second could undo.
    A check of the recovery step itself, not a figure of the cloth: those are taken after a rest
    and before the pass (issue 33), and the rest brings crossings back."""
    rig = SimRig(garment_set("short_sleeve", "train", 3)[2], seed=2)
    rig.reset()
    points = rig.observe().points_xyz.astype(float)
    rig.recovery = False  # the fling ends with the solver's state; the pass runs below
    assert rig.fling(points[0], points[len(points) // 2]).ok
    assert rig.recover() > 0
    assert count_crossings(rig.positions, rig.mesh) == 0


@pytest.mark.slow
def test_cli_preview_writes_png(tmp_path):
    """A whole expert episode drawn as a strip, on a 5 cm grid (the default ~2 cm one took minutes
    here; the strip is drawn the same way); a grid step out of range is refused by name."""
    out = tmp_path / "strip.png"
    command = ["sim", "preview", "--category", "short_sleeve", "--seed", "1", "--out", str(out)]
    refused = CliRunner().invoke(main, [*command, "--spacing", "0.5"])
    assert refused.exit_code == 1 and "Invalid value for '--spacing'" in refused.output and not out.exists()
    result = CliRunner().invoke(main, [*command, "--spacing", "0.05"])
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and out.stat().st_size > 10_000
    import cv2

    image = cv2.imread(str(out))
    assert image.shape[1] == 6 * 320 and image.shape[0] % 240 == 0


def _template_pose(mesh, local_xy: np.ndarray, lift: np.ndarray) -> np.ndarray:
    """(V, 3) world positions of a shirt whose vertices sit at template-frame ``local_xy``,
    raised by ``lift`` (V,) over the canonical height."""
    return np.column_stack([template_to_world(local_xy, mesh.template), mesh.canonical[:, 2] + lift])


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_fold_checks_on_constructed_folds(category):
    """Folds made by hand from the rules: sleeves mirrored across the side seams (fold1), the
    hem half mirrored across the middle line (fold2); the flat shirt is neither."""
    mesh = coarse(category).mesh()
    t = mesh.template
    assert fold_states(mesh.canonical, mesh) == (False, False)
    sleeves = mesh.part == SLEEVE
    local = mesh.rest_2d.copy()
    local[sleeves, 0] = np.sign(local[sleeves, 0]) * (t.body_width - np.abs(local[sleeves, 0]))
    sleeves_in = _template_pose(mesh, local, np.where(sleeves, 0.02, 0.0))
    if category == "short_sleeve":  # long sleeves mirrored at the seam overshoot the body
        assert fold_states(sleeves_in, mesh) == (True, False)
    folded = _folded_in_half(mesh)
    assert fold_states(folded, mesh) == (True, True)
    # turned over (the mirror image, as a shirt lying back up) the checks still hold
    assert fold_states(folded[mesh.mirror], mesh) == (True, True)
    # the hem dragged only half way up is not folded in half
    hem_half = (mesh.part == BODY) & (mesh.rest_2d[:, 1] < t.body_length / 2)
    partial = mesh.rest_2d.copy()
    partial[hem_half, 1] += 0.25 * t.body_length
    assert not fold_states(_template_pose(mesh, partial, np.where(hem_half, 0.02, 0.0)), mesh)[1]


def _folded_in_half(mesh, hem_half_as=None, sleeves_in: bool = True) -> np.ndarray:
    """(V, 3) the shirt as fold1 then fold2 leave it: sleeves folded onto the body
    (``_sleeves_folded_over``, or lying flat out when not ``sleeves_in``) and the hem half's body
    vertices mirrored across the middle line, lying a layer over everything (``hem_half_as``:
    (V, 3) positions to take for the hem half instead)."""
    t = mesh.template
    out = _sleeves_folded_over(mesh) if sleeves_in else mesh.canonical.copy()
    hem_half = (mesh.part == BODY) & (mesh.rest_2d[:, 1] < t.body_length / 2)
    halved = mesh.rest_2d.copy()
    halved[hem_half, 1] = t.body_length - halved[hem_half, 1]
    # turned over by the fold: the hem's front layer lies under its back layer
    height = out[:, 2].max() + 2 * LAYER_GAP - (mesh.canonical[:, 2] - mesh.canonical[:, 2].min())
    hem = np.column_stack([template_to_world(halved, t), height]) if hem_half_as is None else hem_half_as
    out[hem_half] = hem[hem_half]
    return out


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_fold2_is_no_bundle_a_fling_could_land(category):
    """Issue 33 item 3: fold2 needs the folded layer's geometry, not the hem half's mean place
    alone (a flung bundle counted as fold2 with no fold made). Each state here has its collar
    half flat and its hem half's body vertices on average within 0.12 * sqrt(area) of where
    fold2 lays them, which was all the old check asked: folded in half with the sleeves lying
    out, as a fling by the body's sides lands it, and the hem half tucked under the collar half
    (both look alike from above). The shirt folded by the rules passes (``_folded_in_half``)."""
    mesh = garment_set(category, "train", 1)[0].mesh()
    t, scale = mesh.template, np.sqrt(mesh.area)
    hem_half = (mesh.part == BODY) & (mesh.rest_2d[:, 1] < t.body_length / 2)
    folded = _folded_in_half(mesh)
    assert fold_states(folded, mesh) == (True, True)

    def mean_apart(state: np.ndarray) -> float:  # the old check's measure, world frame (it lies in place)
        return float(np.linalg.norm(state[hem_half, :2] - folded[hem_half, :2], axis=1).mean() / scale)

    sleeves_out = _folded_in_half(mesh, sleeves_in=False)
    under = folded.copy()
    under[hem_half, 2] = -folded[hem_half, 2] + 2 * folded[~hem_half, 2].min()
    under[:, 2] += -under[:, 2].min() + LAYER_GAP
    for state in (sleeves_out, under):
        assert mean_apart(state) < 0.12
        assert not fold_states(state, mesh)[1]


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_fold1_needs_the_sleeves_on_top_of_the_body(category):
    """Sleeves folded onto the body pass fold1; the same sleeves tucked under the body (a fling
    often lands a shirt so) fail it, though from the side, in the table plane, both look alike:
    judged in the plane alone, a shirt never folded passed for folded."""
    mesh = garment_set(category, "train", 1)[0].mesh()
    assert fold_states(_sleeves_folded_over(mesh), mesh) == (True, False)
    assert fold_states(_sleeves_folded_over(mesh, under=True), mesh) == (False, False)
    # a shirt lying back up, sleeves folded onto its back: the same fold
    turned = _sleeves_folded_over(mesh)[mesh.mirror] * [-1.0, 1.0, 1.0]
    assert fold_states(turned, mesh)[0]


@pytest.mark.parametrize("category", ["short_sleeve", "long_sleeve"])
def test_fold1_needs_each_sleeve_on_the_body(category):
    """One sleeve folded onto the body and the other tucked under it: half the sleeve cloth lies
    over the body, which the share pooled over both sleeves took for fold1 (the expert's long
    sleeve seed 2 ended fold1 so, one sleeve on top and half the other beside the body)."""
    mesh = garment_set(category, "train", 1)[0].mesh()
    under = _sleeves_folded_over(mesh, under=True)  # the body lifted, both sleeves below it
    over = _sleeves_folded_over(mesh)
    right = mesh.rest_2d[:, 0] < 0
    lift = under[mesh.part == BODY, 2].mean() - over[mesh.part == BODY, 2].mean()
    one_each = under.copy()
    one_each[right & (mesh.part == SLEEVE), 2] = over[right & (mesh.part == SLEEVE), 2] + lift + LAYER_GAP
    assert fold_states(one_each, mesh) == (False, False)
    both_over = under.copy()
    both_over[mesh.part == SLEEVE, 2] = over[mesh.part == SLEEVE, 2] + lift + LAYER_GAP
    assert fold_states(both_over, mesh)[0]  # the same shirt with both sleeves on top is fold1


@pytest.mark.slow
def test_a_lump_landed_by_a_fling_is_not_fold1():
    """Bench/oracle_agreement.py's short-sleeve state 2, flung by the middle of the body and a
    point below the left shoulder, lands a lump (coverage 0.36) whose collar half lies flat
    enough and whose sleeves lie within the body's outline: the plane-only check called it
    fold1 (as it did 10 of 96 single flings there; now none). Its hem half is crumpled and most
    of its sleeves lie over no body cloth. The state is crumpled as it was when this lump was
    found, with a primitive's substeps (``crumple_substeps`` now makes another)."""
    rig = SimRig(garment_set("short_sleeve", "train", 3)[2], seed=2, cloth_config=ClothConfig(crumple_substeps=12))
    rig.reset()
    obs = rig.observe()
    grasps = [np.float32([0.4710082411766052, 0.48418092727661133, 1.0]),
              np.float32([0.7018682956695557, 0.8076944947242737, 1.0])]
    picks = [obs.points_xyz[np.flatnonzero((obs.points_nocs == g).all(axis=1))[0]].astype(float) for g in grasps]
    assert rig.fling(*picks).ok
    after = rig.metrics()
    assert after.coverage < 0.45
    assert not after.fold1


@pytest.mark.slow
def test_expert_folds_flat_shirts():
    """The expert's fold1 then fold2 on canonical flat shirts, front and back up, both
    categories: each fold passes its check (issue 3). Before the layers had friction and the
    cloth a little stretch, the back-up long sleeve's fold1 failed (0.88 of its sleeve vertices
    on the body against the 0.9 rule). The full ~2 cm grid: on the coarse test grid the heavier
    vertices make bending relatively stiff and folded sleeves spring back open."""
    folded = []
    for category in ("short_sleeve", "long_sleeve"):
        for side in ("front_up", "back_up"):
            rig = SimRig(garment_set(category, "train", 1)[0], seed=0)
            flat = rig.mesh.canonical if side == "front_up" else rig.mesh.canonical[rig.mesh.mirror]
            rig.cloth.set_state(flat.copy())
            passed = []
            for folds_done, check in ((0, "fold1"), (1, "fold2")):
                action = expert_action(rig, rig.observe(), folds_done)
                assert action.action_type.value == check
                outcome = execute(rig, action)
                assert outcome.ok, outcome.reason
                passed.append(getattr(rig.metrics(), check))
            folded.append(all(passed) and rig.metrics().fold1)  # fold2 keeps the sleeves on the body
    assert all(folded), folded


@pytest.mark.slow
def test_expert_pulls_out_long_sleeves_after_a_fling():
    """Seed 3's long-sleeve shirt lands from the first fling with its body flat but short of
    smooth (coverage 0.76); rather than fling again, the expert pulls the worst-placed part of
    each side out by pick-and-place, which opens it (to 0.87). Before the untangling pass the
    state was found crumpled and landed with a primitive's 12 substeps (0.75, to 0.84); with
    the pass, that config lands at 0.81 and the expert folds instead."""
    rig = SimRig(garment_set("long_sleeve", "train", 4)[3], seed=3)
    assert rig.reset()[0] == "random_lift"  # as bench/sim_speed.py's episode 3 was
    first = expert_action(rig, rig.observe(), 0)
    assert first.action_type.value == "fling"
    assert execute(rig, first).ok
    before = rig.metrics().coverage
    pull = expert_action(rig, rig.observe(), 0)
    assert pull.action_type.value == "pick_and_place" and pull.points.shape == (4, 3)
    assert execute(rig, pull).ok
    assert rig.metrics().coverage > before + 0.05


def test_rest_lets_the_cloth_lie_without_the_untangling_pass():
    """Issue 33 item 2: ``rest`` is the solver's own step, held by nothing, and no recovery. A
    front-layer disc pushed under the back layer stays through it over the rest (the pass would
    take it back, ``test_untangling_brings_a_layer_pushed_through_the_other_back``); the cloth
    stays finite, above the table and within its edge lengths; the same state rests the same."""
    rig = SimRig(garment_set("short_sleeve", "train", 1)[0], seed=0)
    pushed, _ = _front_disc_under_the_back(rig.mesh)
    rig.cloth.set_state(pushed)
    rig.cloth.pin(np.array([0]), 0, pushed[0])  # a grip left closed is let go: the cloth lies
    outcome = rig.rest(0.5)
    assert outcome.ok and outcome.sim_seconds == pytest.approx(0.5)
    assert len(rig.cloth.pin_vertex) == 0
    assert np.isfinite(rig.positions).all() and rig.positions[:, 2].min() > -0.002
    assert np.abs(rig.cloth.edge_strain()).max() < 0.3
    assert count_crossings(rig.positions, rig.mesh) > 40
    again = SimRig(garment_set("short_sleeve", "train", 1)[0], seed=0)
    again.cloth.set_state(pushed)
    again.rest(0.5)
    np.testing.assert_array_equal(again.positions, rig.positions)


def test_a_crossings_figure_is_taken_after_a_rest_and_before_recovery():
    """``rested_crossings`` rests the rig and counts; a rig that ends each primitive with the
    untangling pass refuses it (its figures read 0 while cloth still went through cloth), and
    ``recover`` runs the pass only when asked, after the figure."""
    rig = SimRig(coarse(), seed=0)
    with pytest.raises(RuntimeError, match="recovery"):
        rig.rested_crossings()
    rig = SimRig(coarse(), seed=0, recovery=False)
    pushed, _ = _front_disc_under_the_back(rig.mesh)
    rig.cloth.set_state(pushed)
    start = rig.cloth.sim_time
    assert rig.rested_crossings(0.2) > 0
    assert rig.cloth.sim_time == pytest.approx(start + 0.2)
    assert rig.recover() > 0
    assert count_crossings(rig.positions, rig.mesh) == 0


@pytest.mark.slow
def test_a_crumple_out_of_reach_is_crumpled_again(monkeypatch):
    """Issue 33 item 3: long sleeve seed 6's random lift dropped 2.8 % of its vertices beyond
    both arms' reach (3 of its flings failed on a grasp no arm could make); the reset lifts it
    again from a new flat pose until every vertex is in reach. A seed whose first drop lands in
    reach (long sleeve seed 0) starts exactly as with one try."""
    def crumpled(index: int) -> SimRig:
        rig = SimRig(garment_set("long_sleeve", "train", 7)[index], seed=index)
        rig.reset("random_lift")
        return rig

    again, in_reach = crumpled(6), crumpled(0)
    assert again.all_in_reach() and in_reach.all_in_reach()
    monkeypatch.setattr(rig_module, "MAX_CRUMPLES", 1)
    assert not crumpled(6).all_in_reach()
    np.testing.assert_array_equal(crumpled(0).positions, in_reach.positions)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 33 item 1: the solver alone lets cloth through cloth")
def test_a_rested_random_fling_is_untangled_and_unstretched():
    """Issue 33's "done means", on the garments' own ~2 cm grid: 1 s of rest after a random_lift
    crumple and after a fling by a random pair of reachable visible points (at least 10 cm
    apart), 3 seeds a category, before any recovery step: a median of at most 5 crossings, no
    edge stretched more than 30 %, no vertex more than 2 mm under the table. Measured from
    outside before item 1: 10 / 6 / 26 and 0 / 29 / 11 crossings after the flings (seeds 0 / 2 / 4);
    here a median of 29.5 over the 12 figures (short sleeves, crumple then fling: 0, 13; 22, 56;
    17, 20), with strain (at most 17 % there) and the table holding: the crossings fail it."""
    crossings, strain, lowest = [], [], []
    for category in ("short_sleeve", "long_sleeve"):
        for seed in (0, 2, 4):
            rig = SimRig(garment_set(category, "train", seed + 1)[seed], seed=seed, recovery=False)
            rig.reset("random_lift")
            for flung in (False, True):
                if flung:
                    points = rig.observe().points_xyz.astype(float)
                    rng = np.random.default_rng(seed)
                    while True:
                        i, j = rng.choice(len(points), 2, replace=False)
                        if (rig.reachable(points[i]) and rig.reachable(points[j])
                                and np.linalg.norm(points[i] - points[j]) >= 0.1):
                            break
                    assert rig.fling(points[i], points[j]).ok
                crossings.append(rig.rested_crossings())
                strain.append(float(rig.cloth.edge_strain().max()))
                lowest.append(float(rig.positions[:, 2].min()))
                rig.recover()
    assert np.median(crossings) <= 5 and max(strain) <= 0.3 and min(lowest) >= -0.002, (crossings, strain, lowest)
