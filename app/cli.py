"""``foldloop web``: the web app and its 3D view (viser) in one served process."""

from __future__ import annotations

import logging

import click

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
    if not no_viewer:
        viewer = start_viewer(application, host, viser_port)
        click.echo(f"FoldLoop 3D view (viser) on port {viewer.port}, embedded in the annotation page")
    click.echo(f"FoldLoop web app on http://{host}:{port}/")
    serve(application, host=host, port=port, threads=threads, ident="foldloop")
