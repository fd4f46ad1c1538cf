"""``foldloop worker``: run collection rounds on the simulator, a recording or a lab's rig, and
``foldloop rig check``: whether a lab's rig is ready for its first round.

    foldloop worker --backend sim                      # every running sim round, polling for more
    foldloop worker --backend sim --round 3 --once     # round 3 until nothing is left, then exit
    foldloop worker --backend replay --replay run.mcap # what the policy would do on recorded frames
    foldloop worker --backend rig --rig mylab.rig:make_rig --calibration lab.yaml   # the lab's robot
    foldloop rig check examples/lab_rig.py:make_rig --calibration examples/lab_calibration.yaml --move
"""

from __future__ import annotations

from pathlib import Path

import click

from store.enums import Backend


@click.command()
@click.option("--backend", type=click.Choice([backend.value for backend in Backend]), default="sim",
              show_default=True, help="Which rounds to run: simulated, replayed from a recording, or on a lab's rig.")
@click.option("--rig", "rig_spec", envvar="FOLDLOOP_RIG", default="",
              help="The rig backend's factory: MODULE:FACTORY, FILE.py:FACTORY or a foldloop.rigs entry point "
                   "[env FOLDLOOP_RIG].")
@click.option("--calibration", type=click.Path(dir_okay=False, path_type=Path), envvar="FOLDLOOP_CALIBRATION",
              default=None, help="The rig's calibration file (YAML or JSON) [env FOLDLOOP_CALIBRATION].")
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
def worker(backend: str, rig_spec: str, calibration: Path | None, round_id: int | None, worker_id: str, once: bool,
           replay_source: Path | None,
           max_steps: int, poll_seconds: float, heartbeat_seconds: float, silent_seconds: float,
           sim_spacing: float | None, image_scale: float, torch_threads: int) -> None:
    """Claim episodes of running rounds, run them and log every step; Ctrl-C or SIGTERM finishes
    the step in flight, gives the episode back and exits."""
    from robot_worker.episode import EpisodeConfig
    from robot_worker.worker import Worker, WorkerConfig
    from store.blobs import open_blob_store
    from store.db import open_database

    source = click.get_current_context().get_parameter_source("rig_spec")
    if Backend(backend) is not Backend.rig and source is click.core.ParameterSource.ENVIRONMENT:
        rig_spec = ""  # FOLDLOOP_RIG in a lab's environment names the rig of its rig workers only
    try:
        config = WorkerConfig(
            backend=Backend(backend), worker_id=worker_id, round_id=round_id, once=once, poll_seconds=poll_seconds,
            heartbeat_seconds=heartbeat_seconds, silent_seconds=silent_seconds,
            episode=EpisodeConfig(max_steps=max_steps, max_unfold_steps=min(8, max(1, max_steps - 2))),
            sim_spacing=sim_spacing, image_scale=image_scale, replay_source=replay_source, torch_threads=torch_threads,
            rig=rig_spec, calibration=calibration,
        )
    except ValueError as error:
        raise click.ClickException(str(error)) from None
    Worker(open_database(), open_blob_store(), config).run(handle_signals=True)


@click.group()
def rig() -> None:
    """A lab's own rig: check it before its first round (see README, "Connect your robot")."""


@rig.command("check")
@click.argument("spec", envvar="FOLDLOOP_RIG", required=False, default="")
@click.option("--calibration", type=click.Path(dir_okay=False, path_type=Path), envvar="FOLDLOOP_CALIBRATION",
              default=None, help="The rig's calibration file (YAML or JSON) [env FOLDLOOP_CALIBRATION].")
@click.option("--move", is_flag=True, help="Also run one fling and one short pick-and-place: the arms move.")
@click.option("--frames", type=click.IntRange(1, 100), default=2, show_default=True, help="Frames to take and check.")
def check(spec: str, calibration: Path | None, move: bool, frames: int) -> None:
    """Build the rig SPEC (MODULE:FACTORY, FILE.py:FACTORY or a foldloop.rigs entry point; default
    FOLDLOOP_RIG), connect it, check its frames, reachability and metrics, and with --move run one
    fling and one pick-and-place. Exit 0 when every check passes, else 1 with the first problem."""
    from robot_worker.calibration import load_calibration
    from robot_worker.rig_check import CheckConfig, check_rig

    loaded = None if calibration is None else load_calibration(calibration)
    if loaded is not None:
        click.echo(f"ok    calibration {calibration}: {loaded.camera.width} x {loaded.camera.height} camera")
    check_rig(spec, CheckConfig(frames=frames, move=move, calibration=loaded), lambda line: click.echo(f"ok    {line}"))
    click.echo(f"rig {spec} passed every check{' (the arms moved)' if move else ''}")
