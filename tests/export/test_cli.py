"""``foldloop export mcap`` and ``foldloop import mcap`` as a user runs them."""

from __future__ import annotations

import json
import os

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from export import mcap_writer
from export.mcap_reader import iter_samples, read_info
from foldloop.cli import main
from store.models import Sample
from store.samples import load_arrays


def run(args: list[str], db_url: str, blob_dir) -> object:
    env = {"FOLDLOOP_DATABASE_URL": db_url, "FOLDLOOP_BLOB_DIR": str(blob_dir)}
    return CliRunner().invoke(main, args, env=env, catch_exceptions=False)


def sample_ids(path) -> list[int]:
    with path.open("rb") as stream:
        return [json.loads(m.data)["sample_id"] for _, _, m in make_reader(stream).iter_messages(topics=["/sample"])]


def test_export_then_import_through_the_cli(exportable, empty_store, tmp_path):
    out = tmp_path / "nested" / "short.mcap"
    result = run(["export", "mcap", str(out), "--category", "short_sleeve", "--compression", "lz4"],
                 exportable.db.url, exportable.blobs.root)
    assert result.exit_code == 0, result.output
    assert f"exported 3 samples to {out}" in result.output and "lz4" in result.output
    assert sample_ids(out) == exportable.short_sleeve_ids
    assert not list(out.parent.glob("*.partial"))

    target_db, target_blobs = empty_store
    result = run(["import", "mcap", str(out)], target_db.url, target_blobs.root)
    assert result.exit_code == 0, result.output
    assert "imported 3 samples, 3 annotations, 1 episodes in 1 rounds" in result.output
    with target_db.session() as session:
        assert session.scalar(select(func.count()).select_from(Sample)) == 3


def test_export_time_window_and_annotated_only(exportable, tmp_path):
    out = tmp_path / "window.mcap"
    result = run(["export", "mcap", str(out), "--since", "2000-01-01T00:00", "--until", "2999-01-01T00:00+02:00",
                  "--annotated-only", "--compression", "none"], exportable.db.url, exportable.blobs.root)
    assert result.exit_code == 0, result.output
    assert sorted(sample_ids(out)) == exportable.annotated_ids


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["export", "mcap", "{out}", "--since", "yesterday"], "--since 'yesterday' is not an ISO 8601 time"),
        (["export", "mcap", "{out}", "--since", "2024-02-01", "--until", "2024-01-01"], "must be before --until"),
        (["import", "mcap", "{bad}"], "is not an MCAP file"),
        (["import", "mcap", "{missing}"], "does not exist"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(exportable, tmp_path, args, message):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not mcap")
    paths = {"out": tmp_path / "x.mcap", "bad": bad, "missing": tmp_path / "missing.mcap"}
    result = run([arg.format(**paths) for arg in args], exportable.db.url, exportable.blobs.root)
    assert result.exit_code == 1
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()


def test_import_refuses_a_second_time(exportable, empty_store, tmp_path):
    target_db, target_blobs = empty_store
    out = tmp_path / "episode.mcap"
    assert run(["export", "mcap", str(out), "--annotated-only"], exportable.db.url, exportable.blobs.root).exit_code == 0
    assert run(["import", "mcap", str(out)], target_db.url, target_blobs.root).exit_code == 0
    again = run(["import", "mcap", str(out)], target_db.url, target_blobs.root)
    assert again.exit_code == 1 and "already imported" in again.output


def test_a_round_exports_whole_and_every_sample_decodes(exportable, tmp_path):
    """Issue 29: ``foldloop export mcap OUT --round 1`` exited with a traceback on PostgreSQL
    (DECLARE CURSOR can only be used in transaction blocks)."""
    out = tmp_path / "round-1.mcap"
    result = run(["export", "mcap", str(out), "--round", "1"], exportable.db.url, exportable.blobs.root)
    assert result.exit_code == 0, result.output
    assert read_info(out).sample_count == len(exportable.long_sleeve_ids)
    samples = list(iter_samples(out))
    assert [sample.record.sample_id for sample in samples] == exportable.long_sleeve_ids
    with exportable.db.session() as session:
        for sample in samples:  # the arrays are the store's, bit for bit
            stored = load_arrays(exportable.blobs, session.get(Sample, sample.record.sample_id))
            assert sample.arrays.keys() == stored.keys()
            assert all(sample.arrays[name].tobytes() == array.tobytes() for name, array in stored.items())


@pytest.mark.parametrize("failure", ["database", "disk"])
def test_an_export_that_fails_midway_is_one_line_exit_1_and_no_file(exportable, tmp_path, monkeypatch, failure):
    """The database gone or the disk full after the first sample: one line that says the file
    was not written, exit code 1, no traceback, and neither OUT nor its partial file left."""
    real = mcap_writer._write_sample
    written = []

    def fails_on_the_second_sample(*args, **kwargs):
        if written:
            if failure == "database":
                raise OperationalError("SELECT", {}, Exception("terminating connection due to administrator command"))
            raise OSError(28, "No space left on device")
        written.append(True)
        return real(*args, **kwargs)

    monkeypatch.setattr(mcap_writer, "_write_sample", fails_on_the_second_sample)
    out = tmp_path / "out" / "round.mcap"
    env = {"FOLDLOOP_DATABASE_URL": exportable.db.url, "FOLDLOOP_BLOB_DIR": str(exportable.blobs.root)}
    result = CliRunner().invoke(main, ["export", "mcap", str(out)], env=env, catch_exceptions=True)
    assert result.exit_code == 1, result.output
    (line,) = result.output.strip().splitlines()
    reason = "terminating connection" if failure == "database" else "No space left on device"
    assert f"the export failed, so {out} was not written" in line and reason in line
    assert "Traceback" not in result.output and not isinstance(result.exception, (OperationalError, OSError))
    assert list(out.parent.iterdir()) == []


def test_an_export_is_readable_like_any_file_and_an_empty_one_is_refused(exportable, tmp_path):
    out = tmp_path / "round.mcap"
    old = os.umask(0o022)
    try:
        result = run(["export", "mcap", str(out)], exportable.db.url, exportable.blobs.root)
    finally:
        os.umask(old)
    assert result.exit_code == 0, result.output
    assert oct(out.stat().st_mode & 0o777) == "0o644"  # mkstemp's 0600 made it private
    empty = tmp_path / "empty.mcap"
    result = run(["export", "mcap", str(empty), "--round", "999"], exportable.db.url, exportable.blobs.root)
    assert result.exit_code == 1 and "no samples match these filters" in result.output
    assert not empty.exists()
