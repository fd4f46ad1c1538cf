"""Ground-truth metrics of a garment state (ClothFunnels' definitions, UniFolding's rewards).

All positions are world frame (V, 3); "projected on the table" means their xy. Distances are
normalised by sqrt(flat area) so garments of any size compare.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_worker.sim.garment import BODY, LAYER_GAP, SLEEVE, GarmentMesh

REWARD_SCALE = 0.072  # R_C = (d_before - d_after) / 0.072, as in ClothFunnels
INLIER_ROUNDS = 5
INLIER_FRACTION = 0.3  # inlier threshold is 0.3 * sqrt(area)
FLAT_RESIDUAL = 0.1  # a part of the body lies flat in place when its mean residual is under this * sqrt(area)
# share of each sleeve's vertices that must lie over body cloth for fold1. Measured (both sleeves
# pooled): the expert's folds of flat shirts 0.97-1.0, 0.84 once fold2 wraps the sleeves round its
# crease; sleeves tucked under the body 0.0-0.03; of 10 single flings the plane-only check passed,
# those with a flat hem half 0.11-0.26. Its fold1 of a flung long sleeve that left one sleeve half
# beside the body: 0.6 pooled, 0.99 and 0.43 per sleeve (long sleeve seed 2, not folded)
ON_BODY_FRACTION = 0.5
# fold2 lays the hem half on the collar half: its body vertices must lie, on average, within
# FOLD2_MEAN (of sqrt(area)) of their mirror images across the body's middle line and
# ON_BODY_FRACTION of them over the collar half's cloth, and the sleeves stay inside the body's
# outline, as fold1 left them. Measured on the expert's 12 long-sleeve held-out episodes (4 cm grid):
# its fold2s 0.93-0.99 of the hem half over the collar half, sleeves 0.98-1.0 inside; the 5 flung
# bundles nearest to passing, of 70 flings on that grid, 0.27-0.80 over, their worse sleeve 0.13-0.58
# inside. The mean alone let a shirt flung half folded, sleeves out, pass.
FOLD2_MEAN = 0.12
SLEEVE_INSIDE_FRACTION = 0.9  # share of each sleeve's vertices within the body's outline (fold1, fold2)


@dataclass(frozen=True)
class Metrics:
    coverage: float
    iou: float
    canonicalisation: float
    alignment: float
    fold1: bool  # both sleeves lie on the body, which lies flat
    fold2: bool  # the body is folded in half, hem half on the collar half, sleeves inside it

    def as_dict(self) -> dict[str, float | bool]:
        return dict(self.__dict__)


def coverage(mask: np.ndarray, canonical_mask: np.ndarray) -> float:
    """Garment pixels / canonical flat garment pixels (same camera)."""
    return float(mask.sum()) / float(max(canonical_mask.sum(), 1))


def iou(mask: np.ndarray, canonical_mask: np.ndarray) -> float:
    """Intersection over union of the garment mask and the canonical flat mask."""
    union = np.logical_or(mask, canonical_mask).sum()
    return float(np.logical_and(mask, canonical_mask).sum()) / float(max(union, 1))


def kabsch_2d(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) minimising |R source + t - target|^2 over (N, 2)."""
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 2:
        raise ValueError(f"need two (N, 2) arrays, got {source.shape} and {target.shape}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cov = (source - mu_s).T @ (target - mu_t)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return rot, mu_t - rot @ mu_s


def robust_rigid(source: np.ndarray, target: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch, then ``INLIER_ROUNDS`` refits on the pairs whose residual is under
    ``INLIER_FRACTION * scale`` (keeps a folded sleeve from dragging the fit)."""
    rot, trans = kabsch_2d(source, target)
    for _ in range(INLIER_ROUNDS):
        residual = np.linalg.norm(source @ rot.T + trans - target, axis=1)
        inliers = residual < INLIER_FRACTION * scale
        if inliers.sum() < 3:
            break
        rot, trans = kabsch_2d(source[inliers], target[inliers])
    return rot, trans


def _distance_pair(current: np.ndarray, canonical: np.ndarray, scale: float) -> tuple[float, float]:
    """(canonicalisation, alignment) for one vertex correspondence."""
    rot, trans = robust_rigid(current, canonical, scale)
    d_canon = np.linalg.norm(current @ rot.T + trans - canonical, axis=1).mean() / scale
    rot_a, trans_a = robust_rigid(canonical, current, scale)
    d_align = np.linalg.norm(canonical @ rot_a.T + trans_a - canonical, axis=1).mean() / scale
    return float(d_canon), float(d_align)


def canonical_distances(positions: np.ndarray, mesh: GarmentMesh) -> tuple[float, float]:
    """(canonicalisation distance, alignment distance), each the minimum over the garment and
    its bilateral mirror image (a shirt turned over is as good as one front up).

    Canonicalisation aligns the current vertices rigidly to the canonical ones and measures what
    is left (deformation); alignment aligns the canonical to the current and measures how far
    that moved them (the pose error)."""
    if positions.shape != mesh.canonical.shape:
        raise ValueError(f"positions must be {mesh.canonical.shape} world frame, got {positions.shape}")
    scale = float(np.sqrt(mesh.area))
    current = positions[:, :2]
    canonical = mesh.canonical[:, :2]
    plain = _distance_pair(current, canonical, scale)
    mirrored = _distance_pair(current, canonical[mesh.mirror], scale)
    return min(plain[0], mirrored[0]), min(plain[1], mirrored[1])


def rewards(before: Metrics, after: Metrics) -> tuple[float, float]:
    """(R_C, R_A): how much an action reduced the canonicalisation and alignment distances."""
    return ((before.canonicalisation - after.canonicalisation) / REWARD_SCALE,
            (before.alignment - after.alignment) / REWARD_SCALE)


def body_frame(positions: np.ndarray, mesh: GarmentMesh) -> np.ndarray:
    """(V, 2) current vertices mapped into the canonical frame by the rigid fit of the body's
    vertices that a fold leaves in place (the half near the collar and the shoulders)."""
    scale = float(np.sqrt(mesh.area))
    anchor = fixed_half(mesh)
    rot, trans = robust_rigid(positions[anchor, :2], mesh.canonical[anchor, :2], scale)
    return positions[:, :2] @ rot.T + trans


def fixed_half(mesh: GarmentMesh) -> np.ndarray:
    """Body vertices on the collar half, which the folds leave in place (fold1 moves the
    sleeves, fold2 lays the hem half onto the collar half)."""
    top = mesh.rest_2d[:, 1] > 0.5 * mesh.template.body_length
    return np.flatnonzero((mesh.part == BODY) & top)


def fold_states(positions: np.ndarray, mesh: GarmentMesh) -> tuple[bool, bool]:
    """(fold1, fold2) of the garment or of its mirror image (a shirt lying back up folds the
    same way), see ``_fold_states``."""
    on_body = _on_body(positions, mesh)
    plain = _fold_states(positions, mesh, on_body)
    mirrored = _fold_states(positions[mesh.mirror], mesh, on_body[mesh.mirror])
    return plain[0] or mirrored[0], plain[1] or mirrored[1]


def _on_body(positions: np.ndarray, mesh: GarmentMesh) -> np.ndarray:
    """(V,) whether body cloth lies under each sleeve vertex (``_lies_over``); False elsewhere.
    A sleeve laid on the body has; a sleeve tucked under it, or lying beside it, has not, though
    all three look alike from the side."""
    sleeve = np.flatnonzero(mesh.part == SLEEVE)
    out = np.zeros(len(positions), dtype=bool)
    out[sleeve] = _lies_over(positions, sleeve, np.flatnonzero(mesh.part == BODY), mesh.template.spacing)
    return out


def _lies_over(positions: np.ndarray, upper: np.ndarray, lower: np.ndarray, spacing: float) -> np.ndarray:
    """(len(upper),) whether each vertex of ``upper`` has a vertex of ``lower`` under it: within
    one grid step ``spacing`` of it on the table and at least half a layer gap lower."""
    top, bottom = positions[upper], positions[lower]
    near = ((top[:, None, :2] - bottom[None, :, :2]) ** 2).sum(axis=2) < spacing ** 2
    below = bottom[None, :, 2] < top[:, None, 2] - 0.5 * LAYER_GAP  # (upper, lower)
    return (near & below).any(axis=1)


def _fold_states(positions: np.ndarray, mesh: GarmentMesh, on_body: np.ndarray) -> tuple[bool, bool]:
    """(fold1, fold2) judged from vertex positions in the body frame (the folding rules: fold1
    lays both sleeves on the body, fold2 folds the body in half, hem onto collar).

    Both need the collar half of the body, which neither fold moves, to be flat (mean residual
    under ``FLAT_RESIDUAL`` * sqrt(area)). fold2: the hem half lies folded flat on the collar
    half (near its vertices' mirror images across the body's middle line, ``FOLD2_MEAN``, and
    over the collar half's cloth, not tucked under it) and the sleeves inside the body's outline
    as fold1 left them: a fling that lands the shirt half folded, sleeves out, made no fold.
    fold1: the
    hem half lies flat too, in place or folded by fold2; of each sleeve's vertices, at least 90 %
    lie within the body's outline (with a margin of 10 % of the body width) and
    ``ON_BODY_FRACTION`` over body cloth (``on_body``, (V,)). Without the last and the hem, a lump
    whose collar half happened to lie flat, or a shirt landed with its sleeves tucked under,
    passed for folded; counted over both sleeves together, one sleeve on the body and the other
    tucked under it or half beside it did."""
    t = mesh.template
    scale = np.sqrt(mesh.area)
    aligned = body_frame(positions, mesh)  # canonical world frame, (V, 2)
    local = np.column_stack([-aligned[:, 0], 0.0 - aligned[:, 1]])  # undo the 180 degree turn
    ys = t.outline[:, 1]
    local[:, 1] += 0.5 * (ys.min() + ys.max())
    anchor = fixed_half(mesh)
    body_flat = np.linalg.norm(aligned[anchor] - mesh.canonical[anchor, :2], axis=1).mean() < FLAT_RESIDUAL * scale
    moving = np.setdiff1d(np.flatnonzero(mesh.part == BODY), anchor)
    target = np.column_stack([mesh.rest_2d[moving, 0], t.body_length - mesh.rest_2d[moving, 1]])
    hem_apart = np.linalg.norm(local[moving] - target, axis=1)
    margin = 0.1 * t.body_width
    inside = ((np.abs(local[:, 0]) <= t.body_width / 2 + margin)
              & (local[:, 1] >= -margin) & (local[:, 1] <= t.body_length + margin))
    sleeves = [(mesh.part == SLEEVE) & (mesh.rest_2d[:, 0] < 0), (mesh.part == SLEEVE) & (mesh.rest_2d[:, 0] > 0)]
    sleeves_inside = all(inside[s].mean() >= SLEEVE_INSIDE_FRACTION for s in sleeves)
    fold2 = bool(body_flat and sleeves_inside and hem_apart.mean() < FOLD2_MEAN * scale
                 and _lies_over(positions, moving, anchor, t.spacing).mean() >= ON_BODY_FRACTION)
    hem_flat = np.linalg.norm(local[moving] - mesh.rest_2d[moving], axis=1).mean() < FLAT_RESIDUAL * scale
    fold1 = bool(body_flat and (hem_flat or fold2) and sleeves_inside
                 and all(on_body[s].mean() >= ON_BODY_FRACTION for s in sleeves))
    return fold1, fold2
