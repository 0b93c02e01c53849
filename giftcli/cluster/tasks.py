"""The shard tasks that run on the workers: each writes its shard's files and record
(which also says what the driver reports: images without keypoints, matches per pair,
so that it merges the shard's file without reading it).

They call the single-machine functions on the shard:
:func:`giftcli.features.extraction.extract_features` (bad images recorded, not raised)
and :func:`giftcli.matching.match_pairs.match_pairs`, each into a sink backed by
:class:`giftcli.io.staged_h5.StagedH5Writer`, so a task rerun after its worker died
resumes inside the shard.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from ..features.detectors import make_detector
from ..features.extraction import extract_features, provenance
from ..io.features_file import FeaturesError, H5FeatureSink, H5FeatureSource
from ..io.matches_file import H5MatchSink, iter_matches0
from ..matching.match_pairs import match_pairs
from ..matching.mutual_nn import MatchConfig
from ..runtime.output_lock import OutputBusyError
from .engine import ClusterError
from .shards import Shard, ShardFiles
from .workers import worker_descriptor

T = TypeVar("T")

BUSY_WAIT_S = 600.0
"""How long a task waits for a shard that another task still writes."""


def _when_free(open_sink: Callable[[], T]) -> T:
    """``open_sink()`` once no other task writes the shard: one of a driver that died
    may still run (its lock goes when it ends, killed or not).

    Raises:
        OutputBusyError: still written after :data:`BUSY_WAIT_S`.
    """
    deadline = time.monotonic() + BUSY_WAIT_S
    while True:
        try:
            return open_sink()
        except OutputBusyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


@dataclass(frozen=True)
class ExtractJob:
    """What every extraction shard shares."""

    image_dir: str
    attrs: dict
    detector: dict  # the detector's config(): make_detector's arguments
    max_side: int | None
    memory_budget: int | None


@dataclass(frozen=True)
class MatchJob:
    """What every matching shard shares."""

    features: str
    attrs: dict
    config: MatchConfig
    device: str


def extract_shard(job: ExtractJob, folder: Path, shard: Shard) -> None:
    """Extract the shard's images into its files.

    Raises:
        ClusterError: this worker would describe otherwise than the driver said.
    """
    files = ShardFiles(Path(folder), shard.id)
    detector, descriptor = make_detector(**job.detector), worker_descriptor()
    here = provenance(detector, descriptor, job.max_side)
    if here != job.attrs:
        differ = ", ".join(
            f"{k}={here.get(k)!r} vs {job.attrs.get(k)!r}"
            for k in sorted(here.keys() | job.attrs.keys())
            if here.get(k) != job.attrs.get(k)
        )
        raise ClusterError(f"a worker would describe otherwise than the driver: {differ}")
    sink = _when_free(lambda: H5FeatureSink(files.data, job.attrs))
    files.listing.write_text("".join(f"{name}\n" for name in shard.items))
    report = extract_features(
        Path(job.image_dir),
        sink,
        detector,
        descriptor,
        job.max_side,
        files.listing,
        memory_budget=job.memory_budget,
    )
    stored = [name for name in shard.items if name not in report.failed]  # in plan order
    empty = [name for name, (count, _) in H5FeatureSource(files.data).shapes().items() if not count]
    files.write_record({"failed": report.failed, "stored": stored, "empty": empty})


def match_shard(job: MatchJob, folder: Path, shard: Shard) -> None:
    """Match the shard's pairs into its files; the record holds them with each one's
    number of matches."""
    files = ShardFiles(Path(folder), shard.id)
    source = H5FeatureSource(Path(job.features))
    pairs = list(shard.items)
    digests = source.digests(sorted({name for pair in pairs for name in pair}))
    sink = _when_free(lambda: H5MatchSink(files.data, job.attrs, digests=digests))
    report = match_pairs(source, pairs, [sink], job.config, job.device)
    if report.failed:  # the shard fails, and its pairs are listed as failed
        raise FeaturesError("; ".join(report.failed.values()))
    counts = [int((m0 >= 0).sum()) for _, m0, _ in iter_matches0(files.data, pairs)]
    files.write_record({"pairs": pairs, "num_matches": counts})
