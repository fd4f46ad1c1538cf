"""How well the fling comparison oracle agrees with the physics (issue 13 item 5).

    .venv/bin/python -m bench.oracle_agreement [--states 2] [--pairs 6] [--first-state 6] [--category long_sleeve]

For each of ``--states`` seeded initial states per category (made as episodes make them,
``SimRig.reset()``, from state ``--first-state`` on: a score calibrated on states 0-5 is reported on
states 6 on, which it was not picked on), it picks ``--pairs`` fling pairs among the visible points (the three
bilateral semantic pairs, two points of one sleeve, then random visible pairs), executes each from
that same state and scores it with ``expert.fling_pair_score``. Prints, per category, the Spearman
rank correlation between score and the coverage the fling reached (within each state, then the
mean over states), the pairwise agreement (of two pairs from one state whose coverages differ by
more than ``TIE_COVERAGE``, how often the higher score reached the higher coverage), how often the
fold1 check claimed a fold after a single fling, and the median crossings after the flings (taken
as ``rig.CROSSINGS_LABEL`` says, on a copy of the rig: the rollout itself goes on unrested).
The defaults take a few minutes on two cores (every fling is simulated); ``--states 6 --pairs 8``
gives the figures quoted in the oracle's docstring. ``--save FILE.npz`` keeps every rollout.

``--ceiling`` also flings every pair a second time with each grasp moved to a visible point
``CLICK_ERROR`` away (a person's click, a predicted point, a real gripper's miss) and prints how
well that second rollout ranks the outcome: no score of the two grasp points can agree with the
physics better than the physics agrees with itself under that error.

``--repeats N`` judges each pair by the mean coverage of N rollouts from the state, the first as it
is and the others from it moved by ``STATE_NOISE`` (far below what a camera or a gripper resolves),
and prints how well the first rollout ranks the mean of the others: how well the rollout oracle
itself agrees with the expected outcome. The fling is chaotic (a tenth of a millimetre changes
the coverage it reaches by 0.04-0.05), so a single rollout is a noisy outcome to judge by; every
ranking is then measured against the mean of all N, the expected outcome a label stands for.

``--coarse SPACING`` (repeatable) also flings every pair on a coarse twin of the garment at that
grid step (``robot_worker.sim.coarse``) and prints how well the twin's coverage ranks the real
one's, and with several, how well their mean does: ``--coarse 0.04 --coarse 0.045`` is the
coarse oracle (``TWIN_SPACINGS``). ``--quick`` also flings every pair on the garment at half the
solver's substeps (``HALF_SUBSTEPS``, the annotator's ``quick`` oracle).
"""

from __future__ import annotations

import argparse
import copy
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from robot_worker.sim.coarse import HALF_SUBSTEPS, CoarseTwin
from robot_worker.sim.expert import fling_pair_score
from robot_worker.sim.garment import garment_set
from robot_worker.sim.metrics import Metrics
from robot_worker.sim.rig import CROSSINGS_LABEL, SimRig

TIE_COVERAGE = 0.02  # coverages nearer than this count as a tie, which no comparison label can get right
MIN_PAIR_DISTANCE = 0.1  # m, as the expert's flings
STATE_NOISE = 1e-4  # m, the standard deviation by which --repeats moves each vertex coordinate
CLICK_ERROR = (0.01, 0.02)  # m: how far --ceiling moves each grasp (a click on a 640 x 480 view misses by about this)
SEMANTIC_PAIRS = (("right_shoulder", "left_shoulder"), ("right_hem", "left_hem"), ("right_cuff", "left_cuff"),
                  ("right_cuff", "right_shoulder"))


def ranks(values: np.ndarray) -> np.ndarray:
    """Ranks from 0, ties sharing their mean rank (as Spearman's coefficient needs)."""
    order = np.argsort(values, kind="mergesort")
    out = np.empty(len(values))
    out[order] = np.arange(len(values))
    for value in np.unique(values):
        same = values == value
        out[same] = out[same].mean()
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation; nan when either side is constant."""
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def pairwise_agreement(score: np.ndarray, outcome: np.ndarray) -> tuple[int, int]:
    """(agreeing, compared): over pairs (i, j) whose outcomes differ by more than TIE_COVERAGE,
    how many the score orders the same way (a score tie counts as half)."""
    agree, compared = 0.0, 0
    for i in range(len(score)):
        for j in range(i + 1, len(score)):
            if abs(outcome[i] - outcome[j]) <= TIE_COVERAGE:
                continue
            compared += 1
            s = np.sign(score[i] - score[j]) * np.sign(outcome[i] - outcome[j])
            agree += 1.0 if s > 0 else 0.5 if s == 0 else 0.0
    return agree, compared


@dataclass
class Agreement:
    """How well one ranking of each state's pairs agrees with another, over states: Spearman's
    rank correlation per state and the pairwise agreement over all of them."""

    correlations: list[float] = field(default_factory=list)
    agree: float = 0.0
    compared: int = 0

    def add(self, ranking: np.ndarray, outcome: np.ndarray) -> None:
        """One state's pairs (rows where either side is nan are left out)."""
        ranking, outcome = np.asarray(ranking, float), np.asarray(outcome, float)
        kept = np.isfinite(ranking) & np.isfinite(outcome)
        if kept.sum() < 2:
            return
        self.correlations.append(spearman(ranking[kept], outcome[kept]))
        a, c = pairwise_agreement(ranking[kept], outcome[kept])
        self.agree, self.compared = self.agree + a, self.compared + c

    def summary(self) -> str:
        valid = [c for c in self.correlations if np.isfinite(c)]
        return (f"rank correlation (Spearman, per state) mean {np.mean(valid) if valid else float('nan'):.2f} "
                f"(per state: {', '.join(f'{c:.2f}' for c in self.correlations)}); pairwise agreement "
                f"{self.agree / max(self.compared, 1):.2f} of {self.compared} comparisons")


def candidate_pairs(rig: SimRig, points_xyz: np.ndarray, points_nocs: np.ndarray, count: int,
                    rng: np.random.Generator) -> list[tuple[int, int]]:
    """Indices of ``count`` distinct reachable visible point pairs at least MIN_PAIR_DISTANCE apart:
    the points nearest (in NOCS) to each semantic pair first, then random ones."""
    ok = np.array([rig.reachable(p) for p in points_xyz])
    pairs: list[tuple[int, int]] = []

    def add(i: int, j: int) -> None:
        if (ok[i] and ok[j] and np.linalg.norm(points_xyz[i] - points_xyz[j]) >= MIN_PAIR_DISTANCE
                and (i, j) not in pairs and (j, i) not in pairs):
            pairs.append((i, j))

    for names in SEMANTIC_PAIRS:
        targets = [rig.mesh.nocs[rig.mesh.keypoints[n], :2] for n in names]
        i, j = (int(np.argmin(np.linalg.norm(points_nocs[:, :2] - t, axis=1))) for t in targets)
        add(i, j)
    for _ in range(50 * count):
        if len(pairs) >= count:
            break
        add(*(int(k) for k in rng.choice(len(points_xyz), 2, replace=False)))
    return pairs[:count]


def fling_from(rig: SimRig, state: np.ndarray, p1: np.ndarray, p2: np.ndarray,
               landed: list[SimRig] | None = None) -> Metrics | None:
    """The metrics a fling by world points ``p1`` and ``p2`` reaches from ``state``; None when the
    rig refuses the grasp. With ``landed``, a copy of the rig as the fling left it, before the
    untangling pass, is appended to it, for a crossings figure after a rest
    (``SimRig.rested_crossings``) outside the rollout's time; the rig itself then runs the pass,
    so its metrics are the ones a worker sees."""
    rig.cloth.set_state(state)
    rig.recovery = landed is None
    try:
        outcome = rig.fling(np.asarray(p1, float), np.asarray(p2, float))
        if outcome.ok and landed is not None:
            landed.append(copy.deepcopy(rig))
            rig.recover()
    finally:
        rig.recovery = True
    return rig.metrics() if outcome.ok else None


def coverage_of(metrics: Metrics | None) -> float:
    return np.nan if metrics is None else metrics.coverage


def nudged(points_xyz: np.ndarray, index: int, rng: np.random.Generator) -> int:
    """A visible point CLICK_ERROR away from point ``index`` (the point itself when none is)."""
    distance = np.linalg.norm(points_xyz - points_xyz[index], axis=1)
    near = np.flatnonzero((distance >= CLICK_ERROR[0]) & (distance <= CLICK_ERROR[1]))
    return int(rng.choice(near)) if len(near) else index


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=2, help="initial states per category")
    parser.add_argument("--pairs", type=int, default=6, help="fling pairs executed from each state")
    parser.add_argument("--first-state", type=int, default=0,
                        help="index of the first state (garment and seed), e.g. past those a score was calibrated on")
    parser.add_argument("--category", choices=["short_sleeve", "long_sleeve"], action="append",
                        help="only these categories (repeatable; default both)")
    parser.add_argument("--save", help="write every rollout to this .npz")
    parser.add_argument("--coarse", type=float, action="append", default=[], metavar="SPACING",
                        help="also fling every pair on a coarse twin of the garment with this grid step (m; repeatable)")
    parser.add_argument("--ceiling", action="store_true",
                        help="also fling every pair with its grasps moved by a click's error (twice the flings)")
    parser.add_argument("--quick", action="store_true",
                        help="also fling every pair on the garment at half the solver's substeps (HALF_SUBSTEPS)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="judge each pair by the mean of this many rollouts, all but the first from the state "
                             "moved by STATE_NOISE (N times the flings)")
    args = parser.parse_args()
    if args.states < 1 or args.pairs < 2 or args.first_state < 0 or args.repeats < 1:
        parser.error("need --states >= 1, --pairs >= 2, --first-state >= 0 and --repeats >= 1")
    saved = defaultdict(list)
    for category in args.category or ["short_sleeve", "long_sleeve"]:
        oracle, ceiling, itself, claimed, flings, knots = Agreement(), Agreement(), Agreement(), 0, 0, []
        twin_agreement = {spacing: Agreement() for spacing in args.coarse}
        twin_seconds, together, rollout_seconds = dict.fromkeys(args.coarse, 0.0), Agreement(), 0.0
        quick, quick_seconds = Agreement(), 0.0
        start = time.perf_counter()
        garments = garment_set(category, "train", args.first_state + args.states)
        for seed, template in enumerate(garments[args.first_state:], start=args.first_state):
            rig = SimRig(template, seed)
            rig.reset()
            twins = {spacing: CoarseTwin(template, rig.mesh, spacing) for spacing in args.coarse}
            halved = SimRig(template, seed, cloth_config=HALF_SUBSTEPS) if args.quick else None
            state, before = rig.positions.copy(), rig.metrics().coverage
            obs = rig.observe()
            pairs = candidate_pairs(rig, obs.points_xyz, obs.points_nocs, args.pairs, np.random.default_rng(seed))
            scores, reached, reruns, expected, repeated, quickly = [], [], [], [], [], []
            twinned = defaultdict(list)
            nudge, noise = np.random.default_rng(10_000 + seed), np.random.default_rng(20_000 + seed)
            for i, j in pairs:
                p1, p2 = obs.points_xyz[i], obs.points_xyz[j]
                began = time.perf_counter()
                landed: list[SimRig] = []
                after = fling_from(rig, state, p1, p2, landed)
                rollout_seconds += time.perf_counter() - began
                if after is None:
                    continue
                flung = rig.positions.astype(np.float32)
                knots.append(landed[0].rested_crossings())
                again = [coverage_of(fling_from(rig, state + noise.normal(0.0, STATE_NOISE, state.shape), p1, p2))
                         for _ in range(args.repeats - 1)]
                reruns.append(np.nanmean(again) if again else np.nan)
                expected.append(np.nanmean([after.coverage, *again]))
                if args.ceiling:
                    i2, j2 = nudged(obs.points_xyz, i, nudge), nudged(obs.points_xyz, j, nudge)
                    repeated.append(coverage_of(fling_from(rig, state, obs.points_xyz[i2], obs.points_xyz[j2])))
                if halved is not None:
                    began = time.perf_counter()
                    quickly.append(coverage_of(fling_from(halved, state, p1, p2)))
                    quick_seconds += time.perf_counter() - began
                for spacing, twin in twins.items():
                    began = time.perf_counter()
                    metrics = twin.fling(state, p1, p2)  # as the coarse oracle does
                    twin_seconds[spacing] += time.perf_counter() - began
                    twinned[spacing].append(metrics.coverage if metrics else np.nan)
                scores.append(fling_pair_score(rig.mesh, obs.points_nocs[i], obs.points_nocs[j]))
                reached.append(after.coverage)
                flings += 1
                claimed += after.fold1
                for key, value in (("category", category), ("seed", seed), ("before", before),
                                   ("nocs_1", obs.points_nocs[i]), ("nocs_2", obs.points_nocs[j]),
                                   ("vertex_1", obs.points_vertex[i]), ("vertex_2", obs.points_vertex[j]),
                                   ("coverage", after.coverage), ("expected", expected[-1]), ("fold1", after.fold1),
                                   ("score", scores[-1]), ("crossings", knots[-1]),
                                   *((f"twin_{spacing}", twinned[spacing][-1]) for spacing in twins),
                                   ("positions", flung)):
                    saved[key].append(value)
            oracle.add(scores, expected)
            if args.repeats > 1:
                itself.add(reached, reruns)
            if args.ceiling:
                ceiling.add(repeated, expected)
            if args.quick:
                quick.add(quickly, expected)
            for spacing in args.coarse:
                twin_agreement[spacing].add(twinned[spacing], expected)
            if len(args.coarse) > 1:  # the coarse oracle's ranking: the twins' mean
                together.add(np.mean([twinned[spacing] for spacing in args.coarse], axis=0), expected)
        print(f"== {category}: {args.states} states (from {args.first_state}) x {args.pairs} pairs, {flings} flings in "
              f"{time.perf_counter() - start:.0f} s wall, {rollout_seconds / max(flings, 1):.2f} s a fling")
        outcome = (f"the mean coverage of {args.repeats} rollouts, {args.repeats - 1} from the state moved by "
                   f"{STATE_NOISE * 1000:g} mm" if args.repeats > 1 else "the coverage the rollout reached")
        print(f"  outcome: {outcome}; ties within {TIE_COVERAGE} left out of the pairwise agreement")
        if args.repeats > 1:
            print(f"  the rollout against its reruns from the moved state (the physics' own noise): {itself.summary()}")
        print(f"  score against the outcome: {oracle.summary()}")
        if args.ceiling:
            print(f"  ceiling, the rollout against itself with grasps {CLICK_ERROR[0] * 100:.0f}-"
                  f"{CLICK_ERROR[1] * 100:.0f} cm off, against the outcome: {ceiling.summary()}")
        if args.quick:
            print(f"  at half the substeps ({quick_seconds / max(flings, 1):.2f} s a fling) against the outcome: "
                  f"{quick.summary()}")
        for spacing, agreement in twin_agreement.items():
            print(f"  coarse twin ({spacing * 100:g} cm grid, {twin_seconds[spacing] / max(flings, 1):.2f} s a fling) "
                  f"against the outcome: {agreement.summary()}")
        if len(args.coarse) > 1:
            print(f"  the twins' mean ({sum(twin_seconds.values()) / max(flings, 1):.2f} s a fling) "
                  f"against the outcome: {together.summary()}")
        print(f"  fold1 check true after a single fling: {claimed} of {flings}")
        print(f"  crossings after the flings ({CROSSINGS_LABEL}): median {np.median(knots) if knots else float('nan'):.0f}")
    if args.save:
        positions = np.empty(len(saved["positions"]), dtype=object)  # vertex counts differ by garment
        positions[:] = saved.pop("positions")
        np.savez(args.save, positions=positions, **{key: np.array(values) for key, values in saved.items()})


if __name__ == "__main__":
    main()
