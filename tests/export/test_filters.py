"""Each export filter selects exactly the samples it names, alone and combined."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from mcap.reader import make_reader
from sqlalchemy import select

from export import mcap_writer
from export.mcap_writer import ExportFilters, count_samples, iter_export
from store.enums import GarmentCategory
from store.errors import InvalidInput
from store.models import Episode, Sample


def exported_ids(exportable, filters: ExportFilters, tmp_path) -> list[int]:
    path = tmp_path / "filtered.mcap"
    path.write_bytes(b"".join(iter_export(exportable.db, exportable.blobs, filters)))
    with path.open("rb") as stream:
        return [json.loads(m.data)["sample_id"] for _, _, m in make_reader(stream).iter_messages(topics=["/sample"])]


def creation_times(exportable) -> dict[int, dt.datetime]:
    with exportable.db.session() as session:
        return dict(session.execute(select(Sample.id, Sample.created_at)).all())


def episode_of(exportable, sample_id: int) -> Episode:
    with exportable.db.session() as session:
        return session.get(Sample, sample_id).episode


CASES = {
    "everything": (lambda e, t: ExportFilters(), lambda e, t: e.all_ids),
    "round": (lambda e, t: ExportFilters(round_id=episode_of(e, e.short_sleeve_ids[0]).round_id), lambda e, t: e.short_sleeve_ids),
    "episode": (lambda e, t: ExportFilters(episode_id=episode_of(e, e.long_sleeve_ids[0]).id), lambda e, t: e.long_sleeve_ids),
    "category": (lambda e, t: ExportFilters(category=GarmentCategory.long_sleeve), lambda e, t: e.long_sleeve_ids),
    "annotated": (lambda e, t: ExportFilters(annotated_only=True), lambda e, t: e.annotated_ids),
    "since": (lambda e, t: ExportFilters(since=t[e.long_sleeve_ids[1]]), lambda e, t: [i for i in e.all_ids if t[i] >= t[e.long_sleeve_ids[1]]]),
    "until": (lambda e, t: ExportFilters(until=t[e.short_sleeve_ids[0]]), lambda e, t: [i for i in e.all_ids if t[i] < t[e.short_sleeve_ids[0]]]),
    "window and category": (
        lambda e, t: ExportFilters(since=t[e.long_sleeve_ids[1]], until=t[e.odd_id], category=GarmentCategory.short_sleeve),
        lambda e, t: [i for i in e.short_sleeve_ids if t[e.long_sleeve_ids[1]] <= t[i] < t[e.odd_id]],
    ),
    "short sleeve and annotated": (
        lambda e, t: ExportFilters(category=GarmentCategory.short_sleeve, annotated_only=True),
        lambda e, t: sorted(set(e.short_sleeve_ids) & set(e.annotated_ids)),
    ),
    "nothing": (lambda e, t: ExportFilters(round_id=999), lambda e, t: []),
}


@pytest.mark.parametrize("case", list(CASES))
def test_filters_select_exactly_what_they_say(exportable, tmp_path, case):
    make_filters, expected = CASES[case]
    times = creation_times(exportable)
    filters = make_filters(exportable, times)
    wanted = sorted(expected(exportable, times))
    assert sorted(exported_ids(exportable, filters, tmp_path)) == wanted
    assert count_samples(exportable.db, filters) == len(wanted)


def test_samples_come_in_episode_and_step_order_across_batches(exportable, tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_writer, "ROWS_PER_BATCH", 2)
    assert exported_ids(exportable, ExportFilters(), tmp_path) == exportable.long_sleeve_ids + exportable.short_sleeve_ids


@pytest.mark.parametrize(
    ("filters", "message"),
    [
        (dict(since=dt.datetime(2024, 1, 2, tzinfo=dt.timezone.utc), until=dt.datetime(2024, 1, 1, tzinfo=dt.timezone.utc)), "must be before"),
        (dict(since=dt.datetime(2024, 1, 1)), "needs a time zone"),
    ],
)
def test_contradictory_filters_are_refused(filters, message):
    with pytest.raises(InvalidInput, match=message):
        ExportFilters(**filters)
