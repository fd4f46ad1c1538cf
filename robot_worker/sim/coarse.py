"""A coarse twin of a simulated garment: the same shirt on a grid about twice as coarse, put in
the fine cloth's shape, so a fling can be tried on it for a fraction of the real rollout's cost.

Why: a comparison label that stands for the physics must know the state (a knotted shirt opens
badly whatever the pair), and a score of the two grasp points alone cannot (``fling_pair_score``).
Rolling the pair out at full resolution knows it but costs seconds a pair. The twin rolls it out
on a few hundred vertices instead; ``bench/oracle_agreement.py --coarse`` says how well its
coverage ranks the full rollout's.

The twin's grid is the template's on a larger step, so each coarse vertex lies in the fine flat
template at a known place on its own layer (front, back or the seam joining them): its position is
interpolated from the fine triangle of that layer around it, which carries over which layer lies
on which (interpolating in 3-D from the nearest fine vertices would not: the two layers lie a
layer gap apart). A grasp on fine vertex ``v`` becomes a grasp on the coarse vertex nearest ``v``
in the template on ``v``'s layer or the seam: a grasp on the front stays on the front.

What it is worth (``bench/oracle_agreement.py --states 10 --pairs 8 --first-state 11 --coarse
0.04 --coarse 0.045``, rank correlation of the twins' coverage with the full rollout's, per state,
then the mean over states, short / long sleeve): the mean of the 4 and 4.5 cm twins 0.73 / 0.73
(0.83 / 0.83 of the comparisons whose coverages differ by more than 0.02 in the right order),
each twin alone 0.75 / 0.72 and 0.57 / 0.66, the grasp-width score 0.47 / 0.32. The two cost
1.4 / 1.9 s a fling against the rollout's 4.0 / 3.7 s (states 0-20, in the same processes).

A single rollout is itself a noisy outcome: the fling is chaotic, and the same pair flung from
the state moved by 0.1 mm (``--repeats 3``) reaches a coverage 0.04-0.05 away (the mean over
states 0-2), so a rollout ranks the mean of two such reruns at only 0.92 / 0.90 (0.94 / 0.94
pairwise, states 11-20), the rollout oracle's own agreement with the expected outcome. Judged
by that mean of three rollouts instead, the twins' mean scores 0.71 / 0.73 (0.81 / 0.84
pairwise) and the width score 0.48 / 0.32: the twins fall short by how their coarser physics
differs (bias), not by the rollout's noise. Other stand-ins, against that mean on states 0-9:
the twins with bending compliance scaled to the grid step (squared or to the fourth power)
0.76-0.79 / 0.70; the fine garment at 6 and 4 substeps (landings at 8) 0.77 / 0.76 and 0.70 /
0.72, for 60-70 % and 55-60 % of a rollout's cost; the mean of a half-substep rollout and the twins
0.84 / 0.86, for more than a rollout costs. The garment itself at half its substeps
(``HALF_SUBSTEPS``, 6 and landings at 12) 0.81 / 0.79 there, and on states 11-20 (``--quick
--repeats 3``) 0.81 / 0.85 (0.87 / 0.93 pairwise; 0.77 / 0.81 against one rollout), for 72 % of
a rollout's cost: the annotator's ``quick`` oracle. Labels that must be the physics' own come from
the rollout (``learner.sim_annotator``'s default).

Before every fling ended with the untangling pass the mean was 0.66 / 0.72; a third twin at
3.5 cm lifted it to 0.74 / 0.75 then, at 3.5 / 4.4 s a fling, too near the rollout's cost to be
worth it. A rollout repeated with its grasps 1-2 cm off ranks like the first at 0.85 / 0.85
(``--ceiling``, states 6-10; 0.88 / 0.87 under earlier physics). With 8 pairs a state, one
state's correlation is uncertain by about 0.3, the mean over ten by about 0.1. The pair of steps
was picked on states 0-5 among 4-5.5 cm twins and their means (0.80 / 0.87 there), under earlier
physics (before the finer crumple and landing substeps, the grippers holding whole stacks and
the untangling pass; 0.77 / 0.60 there now).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from robot_worker.sim.cloth import ClothConfig
from robot_worker.sim.garment import BACK, FRONT, SEAM, GarmentMesh, GarmentTemplate
from robot_worker.sim.metrics import Metrics
from robot_worker.sim.rig import SimRig

# m, the grid steps of the twins the coarse oracle averages (a fine shirt's is 1.5-3.5 cm); see
# the figures above
TWIN_SPACINGS = (0.04, 0.045)
# the solver at half its substeps (primitives and landings), for a fling on the garment itself at
# 72 % of a rollout's cost that ranks the rollouts' mean outcome at 0.81 / 0.85; see the figures above
HALF_SUBSTEPS = ClothConfig(substeps=ClothConfig.substeps // 2, landing_substeps=ClothConfig.landing_substeps // 2)


def layer_faces(mesh: GarmentMesh, layer: int) -> np.ndarray:
    """Indices of the faces of one layer's sheet: the back layer's faces come first in
    ``mesh.faces``, the front's after (seam vertices belong to both)."""
    half = len(mesh.faces) // 2
    return np.arange(half) if layer == BACK else np.arange(half, len(mesh.faces))


def barycentric_2d(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N, T, 3) barycentric weights of each of ``points`` (N, 2) in each of ``triangles`` (T, 3, 2)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    v0, v1 = b - a, c - a
    d = points[:, None, :] - a[None]
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    w1 = (d[..., 0] * v1[:, 1] - v1[:, 0] * d[..., 1]) / den
    w2 = (v0[:, 0] * d[..., 1] - d[..., 0] * v0[:, 1]) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def embedding(fine: GarmentMesh, coarse: GarmentMesh) -> tuple[np.ndarray, np.ndarray]:
    """Where each coarse vertex lies on the fine mesh: (Vc, 3) fine vertex ids and (Vc, 3)
    barycentric weights, in the fine triangle of the coarse vertex's layer (seam vertices in the
    back sheet, which holds the seam) that contains it, or, where the coarse outline pokes out past
    the fine triangles, the one it lies least far outside of (weights below 0: the triangle's plane
    extended, so a flat shirt's twin is flat and of its own shape)."""
    ids = np.zeros((coarse.n_vertices, 3), np.int64)
    weights = np.zeros((coarse.n_vertices, 3))
    for layer in (BACK, FRONT):
        mine = np.flatnonzero((coarse.layer == layer) | ((coarse.layer == SEAM) & (layer == BACK)))
        faces = fine.faces[layer_faces(fine, layer)].astype(np.int64)
        bary = barycentric_2d(coarse.rest_2d[mine], fine.rest_2d[faces])  # (n, T, 3)
        best = bary.min(axis=2).argmax(axis=1)  # inside (all >= 0) where any triangle holds the point
        ids[mine], weights[mine] = faces[best], bary[np.arange(len(mine)), best]
    return ids, weights


def nearest_on_layer(fine: GarmentMesh, coarse: GarmentMesh) -> np.ndarray:
    """(Vf,) for each fine vertex, the nearest coarse vertex in the template on a compatible layer
    (the same one or the seam; a fine seam vertex takes either)."""
    out = np.zeros(fine.n_vertices, np.int64)
    for layer in (BACK, FRONT, SEAM):
        mine = np.flatnonzero(fine.layer == layer)
        allowed = np.arange(coarse.n_vertices) if layer == SEAM else np.flatnonzero(
            (coarse.layer == layer) | (coarse.layer == SEAM))
        distance = np.linalg.norm(fine.rest_2d[mine, None] - coarse.rest_2d[None, allowed], axis=2)
        out[mine] = allowed[distance.argmin(axis=1)]
    return out


class CoarseTwin:
    """The twin of one garment: ``fling(x, p1, p2)`` flings the fine state ``x`` (Vf, 3) by the
    world points ``p1`` and ``p2`` on the coarse grid and returns the coarse garment's metrics, or
    None when the rig refuses the grasp (out of reach, grippers too close)."""

    def __init__(self, template: GarmentTemplate, fine: GarmentMesh, spacing: float) -> None:
        if spacing <= template.spacing:
            raise ValueError(f"the twin's spacing {spacing} must be coarser than the garment's {template.spacing:.3f}")
        self.rig = SimRig(replace(template, spacing=spacing), seed=0)
        self.ids, self.weights = embedding(fine, self.rig.mesh)
        self.grasp_vertex = nearest_on_layer(fine, self.rig.mesh)

    def state(self, x: np.ndarray) -> np.ndarray:
        """(Vc, 3) the coarse garment laid in the shape of the fine positions ``x`` (Vf, 3)."""
        return (x[self.ids] * self.weights[..., None]).sum(axis=1)

    def metrics(self, x: np.ndarray) -> Metrics:
        """The coarse garment's metrics in the shape of ``x``: the "before" of a twin's fling."""
        self.rig.cloth.set_state(self.state(x))
        return self.rig.metrics()

    def fling(self, x: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> Metrics | None:
        # the fine vertices the full rig would grasp (the nearest to each point), then their twins
        fine = [int(np.argmin(np.linalg.norm(x - np.asarray(p, float), axis=1))) for p in (p1, p2)]
        self.rig.cloth.set_state(self.state(x))
        grasps = self.rig.positions[self.grasp_vertex[fine]].copy()
        outcome = self.rig.fling(grasps[0], grasps[1])
        return self.rig.metrics() if outcome.ok else None
