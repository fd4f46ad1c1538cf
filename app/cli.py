"""``foldloop web``: the web app and its 3D view (viser) in one served process."""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path
from typing import Any

import click

from store import accounts
from store.cli import BOOTSTRAP_ACCOUNTS
from store.db import Database

log = logging.getLogger(__name__)


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=5000, show_default=True, type=click.IntRange(1, 65535))
@click.option("--threads", default=8, show_default=True, type=click.IntRange(1, 64))
@click.option("--viser-port", default=8080, show_default=True, type=click.IntRange(0, 65535),
              help="Port of the 3D view (viser) on the same host; 0 picks a free one.")
@click.option("--no-viewer", is_flag=True, help="Serve without the 3D view (points only from the model).")
def web(host: str, port: int, threads: int, viser_port: int, no_viewer: bool) -> None:
    """Serve the web app with waitress (threads, no debug server) and the viser 3D view beside it."""
    from waitress import serve

    from app import create_app
    from app.viewer import start_viewer

    application = create_app()
    warn_if_exposed(host, application.extensions["foldloop.store"][0])
    if not no_viewer:
        viewer = start_viewer(application, host, viser_port)
        click.echo(f"FoldLoop 3D view (viser) on port {viewer.port}, embedded in the annotation page")
    click.echo(f"FoldLoop web app on http://{host}:{port}/")
    serve(application, host=host, port=port, threads=threads, **waitress_options(application))


def waitress_options(application: Any) -> dict[str, Any]:
    """How waitress serves the app. Waitress itself would take request bodies of up to 1 GiB,
    buffered to disk past 512 kB, before the app's limit refuses them: it refuses a body over
    the app's limit as its headers arrive (413) instead."""
    return {"ident": "foldloop", "max_request_body_size": application.config["MAX_CONTENT_LENGTH"]}


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this machine only (a name other than localhost may not be)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def bootstrap_passwords_in_use(db: Database, kept: Path = BOOTSTRAP_ACCOUNTS) -> list[str]:
    """The accounts whose password is still the one ``users bootstrap`` generated and wrote
    into ``kept`` (a file anyone who can read it can log in with)."""
    if not kept.exists():
        return []
    pairs = [line.split(maxsplit=1) for line in kept.read_text().splitlines() if line.strip()]
    return [name for name, password in (pair for pair in pairs if len(pair) == 2)
            if accounts.authenticate(db, name, password) is not None]


def warn_if_exposed(host: str, db: Database, kept: Path = BOOTSTRAP_ACCOUNTS) -> list[str]:
    """Say loudly (stderr, red) when the app listens beyond this machine while bootstrap
    passwords still work; the accounts it warned about."""
    if is_loopback(host):
        return []
    names = bootstrap_passwords_in_use(db, kept)
    if names:
        click.secho(
            f"WARNING: serving on {host}, reachable from other machines, while {', '.join(names)} still "
            f"log in with the bootstrap passwords kept in {kept}. Change them first: "
            "foldloop users set-password NAME",
            fg="red", bold=True, err=True,
        )
    return names
