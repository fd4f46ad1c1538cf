"""How fast ``foldloop export mcap`` writes, and how much memory it needs, against a baseline.

    .venv/bin/python bench/mcap_export.py               # 1,000 samples of 20k points
    .venv/bin/python bench/mcap_export.py --samples 100 # quicker

Builds a throwaway store of realistic samples (``tests/factories.py``: 20k-point clouds,
640x480 RGB, depth and mask, a K=8 prediction), then times, in the same run and on the same
disk:

- baseline: read each sample's arrays from the store exactly as the export does and write
  their raw bytes straight to a file (no MCAP, no encoding, no compression);
- the MCAP export with ``none``, ``lz4`` and ``zstd`` chunk compression.

"payload MB/s" is the arrays' raw bytes per second, the same for every mode, so the modes
compare directly; "file MB" is what lands on disk. Peak memory is the largest growth of the
process's resident set over the run, sampled every 5 ms. Wall and CPU seconds are both shown:
on a shared machine the CPU time is the steadier comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from factories import make_samples  # noqa: E402
from sqlalchemy import select  # noqa: E402

from export.mcap_writer import ExportFilters, write_export  # noqa: E402
from store.blobs import LocalBlobStore  # noqa: E402
from store.db import Database  # noqa: E402
from store.migrate import upgrade  # noqa: E402
from store.models import Sample  # noqa: E402
from store.samples import load_arrays  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")


def resident_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * PAGE


class PeakMemory:
    """The largest resident-set growth while the block runs, sampled by a thread."""

    def __enter__(self) -> PeakMemory:
        self.start = self.peak = resident_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, resident_bytes())

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, resident_bytes())

    @property
    def growth_mb(self) -> float:
        return (self.peak - self.start) / 1e6


@dataclass
class Result:
    mode: str
    seconds: float
    cpu_seconds: float
    file_bytes: int
    peak_growth_mb: float


def baseline(db: Database, blobs: LocalBlobStore, out: Path) -> int:
    """Each sample's arrays, read as the export reads them, written raw (plus its row as JSON)."""
    written = 0
    with db.session() as session, out.open("wb") as stream:
        for sample in session.scalars(select(Sample).order_by(Sample.id).execution_options(yield_per=32)):
            for array in load_arrays(blobs, sample).values():
                written += stream.write(array.tobytes())
            written += stream.write(json.dumps({"camera": sample.camera, "prediction": sample.prediction}).encode())
    return written


def export(compression: str) -> Callable[[Database, LocalBlobStore, Path], int]:
    def run(db: Database, blobs: LocalBlobStore, out: Path) -> int:
        with out.open("wb") as stream:
            return write_export(db, blobs, stream, ExportFilters(), compression=compression)  # type: ignore[arg-type]

    return run


def payload_bytes(db: Database, blobs: LocalBlobStore) -> int:
    with db.session() as session:
        sample = session.scalars(select(Sample).limit(1)).one()
        count = len(list(session.scalars(select(Sample.id))))
    return count * sum(array.nbytes for array in load_arrays(blobs, sample).values())


def measure(mode: str, run: Callable[[Database, LocalBlobStore, Path], int], db: Database, blobs: LocalBlobStore, folder: Path) -> Result:
    out = folder / f"{mode}.out"
    with PeakMemory() as memory:
        started, cpu_started = time.perf_counter(), time.process_time()
        run(db, blobs, out)
        with out.open("rb+") as stream:  # include getting the bytes to the disk in the time
            os.fsync(stream.fileno())
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    size = out.stat().st_size
    out.unlink()
    return Result(mode, seconds, cpu_seconds, size, memory.growth_mb)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--points", type=int, default=20_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="foldloop-bench-") as tmp:
        folder = Path(tmp)
        url = f"sqlite:///{folder / 'bench.db'}"
        upgrade(url)
        db, blobs = Database(url), LocalBlobStore(folder / "blobs")
        started = time.perf_counter()
        make_samples(db, blobs, args.samples, points=args.points)
        print(f"store: {args.samples} samples of {args.points} points built in {time.perf_counter() - started:.0f} s")
        payload = payload_bytes(db, blobs)
        modes = {"baseline": baseline, "none": export("none"), "lz4": export("lz4"), "zstd": export("zstd")}
        measure("warm-up", baseline, db, blobs, folder)  # page cache and imports, not timed
        results = [measure(mode, run, db, blobs, folder) for mode, run in modes.items()]
        db.dispose()
    print(f"payload {payload / 1e6:.0f} MB ({payload / args.samples / 1e6:.2f} MB a sample)")
    print(f"{'mode':<9} {'wall s':>7} {'cpu s':>7} {'samples/s':>10} {'payload MB/s':>13} {'file MB':>8} "
          f"{'file MB/s':>10} {'peak MB':>8}")
    for result in results:
        print(
            f"{result.mode:<9} {result.seconds:7.2f} {result.cpu_seconds:7.2f} {args.samples / result.seconds:10.1f} "
            f"{payload / result.seconds / 1e6:13.0f} {result.file_bytes / 1e6:8.0f} "
            f"{result.file_bytes / result.seconds / 1e6:10.0f} {result.peak_growth_mb:8.1f}"
        )
    base = results[0]
    print("slowdown vs baseline (wall / cpu): " + ", ".join(
        f"{r.mode} {r.seconds / base.seconds:.2f}x / {r.cpu_seconds / base.cpu_seconds:.2f}x" for r in results[1:]))
    print("(rates use wall time; on a busy machine the cpu column is the steadier comparison)")


if __name__ == "__main__":
    main()
