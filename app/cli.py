"""``foldloop web``: the web app (and its 3D view) in one served process."""

from __future__ import annotations

import logging

import click

log = logging.getLogger(__name__)


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=5000, show_default=True, type=click.IntRange(1, 65535))
@click.option("--threads", default=8, show_default=True, type=click.IntRange(1, 64))
def web(host: str, port: int, threads: int) -> None:
    """Serve the web app with waitress (threads, no debug server)."""
    from waitress import serve

    from app import create_app

    application = create_app()
    click.echo(f"FoldLoop web app on http://{host}:{port}/")
    serve(application, host=host, port=port, threads=threads, ident="foldloop")
