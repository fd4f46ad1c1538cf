"""Which annotations stand. An edit never changes a row: it adds one whose ``supersedes_id``
names the row it replaces (``store.leasing.edit``), so the answers that count (for training,
for annotator statistics, in an export) are the rows no other row supersedes. The rule lives
here once, as a SQL condition for queries on the store and as a filter for rows already read
(an export's records), so the two cannot drift apart."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Protocol, TypeVar

from sqlalchemy import ColumnElement, select

from store.models import Annotation


class _Superseding(Protocol):
    supersedes_id: int | None


T = TypeVar("T", bound=_Superseding)


def standing() -> ColumnElement[bool]:
    """A WHERE condition on ``Annotation``: no other row supersedes this one."""
    return Annotation.id.not_in(select(Annotation.supersedes_id).where(Annotation.supersedes_id.is_not(None)))


def standing_of(annotations: Iterable[T], id_of: Callable[[T], int]) -> list[T]:
    """The ``annotations`` (in their order) that no other one of them supersedes; ``id_of``
    gives a row's annotation id (``Annotation.id``, an export record's ``annotation_id``)."""
    rows = list(annotations)
    superseded = {row.supersedes_id for row in rows}
    return [row for row in rows if id_of(row) not in superseded]
