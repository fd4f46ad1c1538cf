"""``foldloop worker``: run collection rounds on the simulator or on a recording.

    foldloop worker --backend sim                      # every running sim round, polling for more
    foldloop worker --backend sim --round 3 --once     # round 3 until nothing is left, then exit
    foldloop worker --backend replay --replay run.mcap # what the policy would do on recorded frames
"""

from __future__ import annotations

from pathlib import Path

import click

from store.enums import Backend


@click.command()
@click.option("--backend", type=click.Choice([Backend.sim.value, Backend.replay.value]), default="sim",
              show_default=True, help="Which rounds to run: simulated, or replayed from a recording.")
@click.option("--round", "round_id", type=int, default=None, help="Only this round.")
@click.option("--worker-id", default="", help="Name in the store (default <host>-<pid>).")
@click.option("--once", is_flag=True, help="Exit when nothing is left to claim instead of polling.")
@click.option("--replay", "replay_source", type=click.Path(exists=True, path_type=Path), default=None,
              help="The replay backend's recording: an MCAP export or a folder of .npz frames.")
@click.option("--max-steps", type=click.IntRange(1, 100), default=10, show_default=True,
              help="Executed actions before an episode fails.")
@click.option("--poll", "poll_seconds", type=click.FloatRange(min=0.1), default=2.0, show_default=True)
@click.option("--heartbeat", "heartbeat_seconds", type=click.FloatRange(min=0.1), default=5.0, show_default=True)
@click.option("--silent-after", "silent_seconds", type=click.FloatRange(min=1.0), default=60.0, show_default=True,
              help="Seconds without a heartbeat after which a worker's episode is given back.")
@click.option("--sim-spacing", type=click.FloatRange(0.01, 0.1), default=None,
              help="Simulated cloth grid step in metres (coarser is faster; default each garment's ~2 cm).")
@click.option("--image-scale", type=click.FloatRange(0.1, 1.0), default=1.0, show_default=True,
              help="Simulated camera resolution relative to 640 x 480.")
@click.option("--threads", "torch_threads", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Torch threads for predict (one measured as fast as two for the tiny model on a busy 2-core machine).")
def worker(backend: str, round_id: int | None, worker_id: str, once: bool, replay_source: Path | None,
           max_steps: int, poll_seconds: float, heartbeat_seconds: float, silent_seconds: float,
           sim_spacing: float | None, image_scale: float, torch_threads: int) -> None:
    """Claim episodes of running rounds, run them and log every step; Ctrl-C or SIGTERM finishes
    the step in flight, gives the episode back and exits."""
    from robot_worker.episode import EpisodeConfig
    from robot_worker.worker import Worker, WorkerConfig
    from store.blobs import open_blob_store
    from store.db import open_database

    config = WorkerConfig(
        backend=Backend(backend), worker_id=worker_id, round_id=round_id, once=once, poll_seconds=poll_seconds,
        heartbeat_seconds=heartbeat_seconds, silent_seconds=silent_seconds,
        episode=EpisodeConfig(max_steps=max_steps, max_unfold_steps=min(8, max(1, max_steps - 2))), sim_spacing=sim_spacing,
        image_scale=image_scale, replay_source=replay_source, torch_threads=torch_threads,
    )
    Worker(open_database(), open_blob_store(), config).run(handle_signals=True)
