"""Time the garment simulator and measure the scripted expert (issue 3).

    .venv/bin/python -m bench.sim_speed --episodes 50 [--category short_sleeve]

Prints wall seconds per crumple, fling, pick-and-place, render and whole expert episode for
both categories; the real-time factor (simulated / wall seconds); the renderer against open3d's
RaycastingScene in the same process; and, over seeded expert episodes, the fraction reaching
coverage >= 0.8 within 5 flings, the fold1+fold2 success rate and mean coverage after each step;
and how knotted the solver leaves the garment (edge-triangle crossings more than
``crossings.LOCAL_HOPS`` mesh edges apart, after the crumple and after each kind of primitive),
each taken as ``rig.CROSSINGS_LABEL`` says: after ``REST_SECONDS`` of rest (``SimRig.rest``) and
before the untangling pass, which then runs, so the episode goes on as the worker's would, with
the cloth's rest between primitives (its wall time is not counted in the episode's).
Prints the machine's load average too: other processes skew the wall times.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import numpy as np

from robot_worker.sim.camera import render
from robot_worker.sim.expert import UNFOLDING, run_expert_episode
from robot_worker.sim.garment import garment_set
from robot_worker.sim.rig import CROSSINGS_LABEL, SimRig
from store.enums import ActionType


class CrossingsAfterEachPrimitive(SimRig):
    """A SimRig that counts crossings after every primitive it runs (``_run`` is where each of
    fling, pick_and_place and drag ends), outside the primitive's timed wall seconds: it rests the
    cloth, counts, and only then runs the untangling pass the primitive would have ended with
    (``recovery`` is off), so no figure is taken from the state the pass makes."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, recovery=False, **kwargs)
        self.crossings_after: list[int] = []
        self.measuring_seconds = 0.0  # wall seconds of the rests and counts, kept out of the episode's

    def rested_then_recovered(self) -> int:
        """The crossings after a rest (``rested_crossings``), then the recovery step."""
        start = time.perf_counter()
        count = self.rested_crossings()
        self.recover()
        self.measuring_seconds += time.perf_counter() - start
        return count

    def _run(self, action, points):
        outcome = super()._run(action, points)
        self.crossings_after.append(self.rested_then_recovered())
        return outcome


def open3d_render_seconds(rig: SimRig, repeats: int = 5) -> float:
    import open3d as o3d

    cam = rig.camera
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(rig.positions.astype(np.float32)),
                        o3d.core.Tensor(rig.mesh.faces.astype(np.uint32)))
    v, u = np.mgrid[0:cam.height_px, 0:cam.width]
    k = cam.intrinsics
    dirs = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0], (v + 0.5 - k[1, 2]) / k[1, 1], np.ones(u.shape)], -1)
    dirs = dirs @ cam.extrinsics[:3, :3].T
    rays = o3d.core.Tensor(np.concatenate([np.broadcast_to(cam.extrinsics[:3, 3], dirs.shape), dirs], -1)
                           .reshape(-1, 6).astype(np.float32))
    start = time.perf_counter()
    for _ in range(repeats):
        scene.cast_rays(rays)
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="expert episodes per category")
    parser.add_argument("--category", choices=["short_sleeve", "long_sleeve"], action="append",
                        help="only these categories (repeatable; default both), e.g. one per process")
    args = parser.parse_args()
    # other processes on the machine skew every wall time: say how loaded it was
    print("load average (1, 5, 15 min) at the start: " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    for category in args.category or ["short_sleeve", "long_sleeve"]:
        garments = garment_set(category, "train", args.episodes)
        times, sim_seconds = defaultdict(list), defaultdict(list)
        smoothed, smoothed_unfolding, folded = 0, 0, 0
        coverage_after = defaultdict(list)
        crossings = defaultdict(list)
        for seed, template in enumerate(garments):
            rig = CrossingsAfterEachPrimitive(template, seed)
            start = time.perf_counter()
            recipe, outcome = rig.reset()
            times[f"crumple ({recipe})"].append(outcome.wall_seconds)
            sim_seconds["crumple"].append(outcome.sim_seconds)
            t0 = time.perf_counter()
            render(rig.positions, rig.mesh.faces, rig.camera)
            times["render"].append(time.perf_counter() - t0)
            crumple_crossings = rig.rested_then_recovered()
            records = run_expert_episode(rig)
            times["expert episode (crumple included)"].append(time.perf_counter() - start - rig.measuring_seconds)
            crossings["after the crumple"].append(crumple_crossings)
            executed = [r.action.action_type.value for r in records if r.outcome is not None]
            for kind, count in zip(executed, rig.crossings_after, strict=True):
                crossings[f"after a {kind}"].append(count)
            # the figure counts flings; the expert also pulls tucked sleeves out by
            # pick-and-place, so the same figure over all unfolding actions is printed too
            flings, unfolding, reached, reached_unfolding = 0, 0, False, False
            for step, record in enumerate(records):
                kind = record.action.action_type
                coverage_after[step].append(record.after.coverage)
                if record.outcome is not None:
                    name = "fling" if kind is ActionType.fling else "drag" if kind is ActionType.drag else "pick-and-place"
                    times[name].append(record.outcome.wall_seconds)
                    sim_seconds[name].append(record.outcome.sim_seconds)
                if kind is ActionType.fling:
                    flings += 1
                    reached |= flings <= 5 and record.after.coverage >= 0.8
                if kind in UNFOLDING:
                    unfolding += 1
                    reached_unfolding |= unfolding <= 5 and record.after.coverage >= 0.8
            already = records[0].before.coverage >= 0.8
            smoothed += reached or already
            smoothed_unfolding += reached_unfolding or already
            fold1 = any(r.action.action_type is ActionType.fold1 and r.after.fold1 for r in records)
            fold2 = any(r.action.action_type is ActionType.fold2 and r.after.fold2 for r in records)
            folded += fold1 and fold2
        print(f"== {category}: {args.episodes} episodes")
        for name, values in sorted(times.items()):
            print(f"  {name:36s} wall {np.mean(values):7.3f} s (max {np.max(values):.3f}, n={len(values)})")
        for name, values in sorted(sim_seconds.items()):
            wall = times.get(name) or [w for k, v in times.items() if k.startswith(name) for w in v]
            print(f"  real-time factor {name:19s} {np.sum(values) / np.sum(wall):.2f} (simulated s / wall s)")
        o3d_seconds = open3d_render_seconds(rig)
        print(f"  render: ours {np.mean(times['render']) * 1e3:.2f} ms vs open3d RaycastingScene "
              f"{o3d_seconds * 1e3:.2f} ms (ratio {o3d_seconds / np.mean(times['render']):.1f}x)")
        print(f"  coverage >= 0.8 within 5 flings: {smoothed / args.episodes:.2f}")
        print(f"  coverage >= 0.8 within 5 unfolding actions (flings, drags, pulls): "
              f"{smoothed_unfolding / args.episodes:.2f}")
        print(f"  fold1 + fold2 success rate:      {folded / args.episodes:.2f}")
        print(f"  non-local crossings ({CROSSINGS_LABEL}; edges through the garment; {len(rig.cloth.edges)} edges): " + ", ".join(
            f"{name} median {np.median(v):.0f} (max {np.max(v)})" for name, v in crossings.items()))
        print("  mean coverage after step: " + ", ".join(
            f"{step + 1}: {np.mean(v):.2f} (n={len(v)})" for step, v in sorted(coverage_after.items())))
        print("  load average (1, 5, 15 min) now: " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
