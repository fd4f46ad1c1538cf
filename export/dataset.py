"""The samples of an MCAP export as a dataset the learner can train from, without the store.

Plain Python (no torch at import): iterating yields ``ExportedSample`` objects with the exact
arrays, the prediction and the annotations; the learner wraps it in whatever loader it uses.
Reading streams the file, so a dataset larger than memory iterates fine.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from export.mcap_reader import ExportedSample, ExportInfo, iter_samples, read_info
from export.schemas import ANNOTATION_TOPIC


class McapDataset:
    """Iterate an export's samples: ``for sample in McapDataset(path): sample.arrays["xyz"]``.

    Args:
        path: an MCAP file written by ``foldloop export mcap``; checked on construction, so a
            truncated file or an unknown schema version fails here with ``InvalidExport``.
        annotated_only: skip samples nobody has annotated (the human-feedback set).
    """

    def __init__(self, path: str | Path, *, annotated_only: bool = False) -> None:
        self.path = Path(path)
        self.annotated_only = annotated_only
        self.info: ExportInfo = read_info(self.path)

    def __len__(self) -> int:
        if self.annotated_only:
            return self.info.message_counts.get(ANNOTATION_TOPIC, 0)
        return self.info.sample_count

    def __iter__(self) -> Iterator[ExportedSample]:
        for sample in iter_samples(self.path):
            if self.annotated_only and not sample.annotations:
                continue
            yield sample
