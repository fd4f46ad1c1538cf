"""``foldloop export mcap`` and ``foldloop import mcap``: datasets to and from MCAP files.

Thin commands over ``export.mcap_writer`` and ``export.importer``; errors a user can cause
surface as one line and exit code 1 (see ``foldloop.cli.LazyGroup``). An export that fails
midway (the database or the disk) says so in one line too, exit code 1, and leaves no file:
the traceback is logged at debug level (``foldloop -v``).
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import click
from sqlalchemy.exc import DBAPIError
from tqdm import tqdm

from export.importer import import_mcap
from export.mcap_reader import read_info
from export.mcap_writer import COMPRESSIONS, ExportFilters, count_samples, write_export
from store.blobs import open_blob_store
from store.db import open_database
from store.enums import GarmentCategory
from store.errors import InvalidInput

log = logging.getLogger(__name__)


def parse_time(text: str | None, option: str) -> dt.datetime | None:
    """An ISO 8601 time; one without a zone is read as UTC."""
    if text is None:
        return None
    try:
        moment = dt.datetime.fromisoformat(text)
    except ValueError:
        raise InvalidInput(f"{option} {text!r} is not an ISO 8601 time such as 2024-05-01T12:00") from None
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=dt.timezone.utc)


def _umask() -> int:
    """The process's umask (reading it means setting it; it is put straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@click.group()
def export() -> None:
    """Export samples and their annotations to files other tools open."""


@export.command("mcap")
@click.argument("out", type=click.Path(dir_okay=False, writable=True, path_type=Path))
@click.option("--round", "round_id", type=int, help="Only this collection round.")
@click.option("--episode", "episode_id", type=int, help="Only this episode.")
@click.option("--category", type=click.Choice([category.value for category in GarmentCategory]),
              help="Only rounds of this garment category.")
@click.option("--since", help="Samples created at or after this ISO 8601 time (UTC unless zoned).")
@click.option("--until", help="Samples created before this ISO 8601 time (UTC unless zoned).")
@click.option("--annotated-only", is_flag=True, help="Only samples with at least one annotation.")
@click.option("--compression", type=click.Choice(list(COMPRESSIONS)), default="zstd", show_default=True)
def export_mcap(out: Path, round_id: int | None, episode_id: int | None, category: str | None,
                since: str | None, until: str | None, annotated_only: bool, compression: str) -> None:
    """Write the selected samples to OUT as an MCAP file that opens in Foxglove."""
    filters = ExportFilters(
        round_id=round_id,
        episode_id=episode_id,
        category=None if category is None else GarmentCategory(category),
        since=parse_time(since, "--since"),
        until=parse_time(until, "--until"),
        annotated_only=annotated_only,
    )
    db, blobs = open_database(), open_blob_store()
    try:
        total = count_samples(db, filters)
        if total == 0:  # an empty file would only look like an export
            raise InvalidInput(f"no samples match these filters, so nothing was exported and {out} was not written")
        size = _write_whole(out, total, lambda stream, bar: write_export(
            db, blobs, stream, filters, compression=compression, on_sample=bar.update))  # type: ignore[arg-type]
    except (DBAPIError, OSError) as error:  # the database or the disk failed, maybe midway
        log.debug("the export to %s failed", out, exc_info=True)
        raise click.ClickException(f"the export failed, so {out} was not written: {_reason(error)}") from None
    finally:
        db.dispose()
    click.echo(f"exported {total} samples to {out} ({size / 1e6:.1f} MB, {compression})")


def _write_whole(out: Path, total: int, write: Callable[[BinaryIO, tqdm], int]) -> int:
    """Write OUT with ``write(stream, progress bar)``, whole or not at all: written beside OUT
    and renamed at the end, so a failed export never leaves half a file."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, partial = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial")
    try:
        with os.fdopen(fd, "wb") as stream, tqdm(total=total, unit="sample", desc="export", disable=None) as bar:
            size = write(stream, bar)
        # mkstemp makes the file private (0600); an export is shared like any file the user writes
        os.chmod(partial, 0o666 & ~_umask())
        os.replace(partial, out)
    except BaseException:
        Path(partial).unlink(missing_ok=True)
        raise
    return size


def _reason(error: BaseException) -> str:
    """The first line of what went wrong: the database's own message for a database error."""
    if isinstance(error, DBAPIError) and error.orig is not None:
        error = error.orig
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


@click.group("import")
def import_() -> None:
    """Import datasets that FoldLoop exported."""


@import_.command("mcap")
@click.argument("source", type=click.Path(dir_okay=False, path_type=Path))
def import_mcap_command(source: Path) -> None:
    """Rebuild the samples and annotations of an MCAP export in this store (all or nothing)."""
    info = read_info(source)
    db, blobs = open_database(), open_blob_store()
    phases = ["check"]
    with tqdm(total=2 * info.sample_count, unit="sample", desc="check", disable=None) as bar:

        def advance(phase: str) -> None:
            if phases[-1] != phase:
                phases.append(phase)
                bar.set_description(phase)
            bar.update()

        result = import_mcap(db, blobs, source, on_sample=advance)
    click.echo(
        f"imported {result.samples} samples, {result.annotations} annotations, {result.episodes} episodes "
        f"in {result.rounds} rounds from {source} (export {result.export_id})"
    )
