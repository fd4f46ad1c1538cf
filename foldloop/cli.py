"""The one console script, ``foldloop``, that fronts every process.

Each package owns its own commands (``store/cli.py``, ``app/cli.py``, ...). They are imported
lazily, so ``foldloop status`` does not pay for importing torch or open3d.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
from typing import Any

import click

# OpenMP threads that spin while waiting starve the working thread whenever another process
# holds a core (measured: 0.67 vs 9.0 training samples/s on a busy 2-core machine). It must be
# set before torch loads, which the lazily imported commands do after this point.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from store.errors import FoldLoopError

# command name -> "module:attribute" of a click command or group
COMMANDS: dict[str, str] = {
    "db": "store.cli:db",
    "users": "store.cli:users",
    "tokens": "store.cli:tokens",
    "status": "store.cli:status",
    "sim": "robot_worker.sim.cli:sim",
    "worker": "robot_worker.cli:worker",
    "rig": "robot_worker.cli:rig",
    "garments": "store.cli:garments",
    "rounds": "store.cli:rounds_group",
    "web": "app.cli:web",
    "export": "export.cli:export",
    "import": "export.cli:import_",
    "annotate-sim": "learner.sim_annotator:annotate_sim",
    "up": "foldloop.up:up",
    "pretrain": "learner.cli:pretrain",
    "learner": "learner.cli:learner",
}


class LazyGroup(click.Group):
    """A group that imports a subcommand's module only when that subcommand runs, and turns
    the errors a user can cause into one line and exit code 1 instead of a traceback."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module_name, attribute = target.split(":")
        return getattr(importlib.import_module(module_name), attribute)

    def main(self, *args: Any, **kwargs: Any) -> Any:
        """Exit 1 on every kind of bad input, usage errors included (click's default is 2)."""
        try:
            return super().main(*args, standalone_mode=False, **kwargs)
        except click.ClickException as error:
            error.show()
            sys.exit(1)
        except click.Abort:
            click.echo("Aborted.", err=True)
            sys.exit(1)

    def invoke(self, ctx: click.Context) -> Any:
        from sqlalchemy.exc import OperationalError

        try:
            return super().invoke(ctx)
        except FoldLoopError as error:  # what a user can cause; anything else is a bug, with its traceback
            raise click.ClickException(str(error)) from None
        except OperationalError as error:
            reason = str(error.orig).strip().splitlines()[0] if error.orig else str(error)
            raise click.ClickException(f"cannot use the database: {reason}") from None


@click.group(cls=LazyGroup)
@click.option("-v", "--verbose", is_flag=True, help="Log debug messages.")
@click.version_option(package_name="foldloop")
def main(verbose: bool) -> None:
    """FoldLoop: robot garment folding with people in the loop."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not verbose:
        logging.getLogger("alembic").setLevel(logging.WARNING)
