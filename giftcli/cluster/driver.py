"""``gift extract --cluster`` and ``gift match --cluster``: plan, run, merge.

Both take the sinks a single-machine run would write into (already opened, so the
outputs' checks and locks are the usual ones) and end them the same way: closed after
a complete run, aborted (keeping what is merged) after an error or an interrupt.

The merge puts each finished shard into the sinks as a whole, in plan order (which
fixes a COLMAP database's image ids): an HDF5 output stages the shard's file itself
and copies its groups in at the next commit, a database writes it in one transaction
(``put_file`` of the sinks). What the driver reports (images without keypoints,
matches per pair) comes from the shard's record, so it never reads the arrays of an
HDF5 shard.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from ..features.extraction import ExtractReport, provenance
from ..io.features_file import H5FeatureSource
from ..io.images import ImageError, list_images
from ..matching.match_pairs import MatchReport, match_provenance
from ..matching.mutual_nn import MatchConfig
from ..matching.pairs import dedup_pairs
from ..types import Descriptor, Detector, FeatureSink, MatchSink, Pair
from .engine import ClusterError, ClusterSpec, require_dask, run_shards
from .shards import Shard, make_shards

logger = logging.getLogger("giftcli")

EXTRACT_SHARD_SIZE = 16
"""Images per extraction task (about 10 s of work on one CPU core)."""
MATCH_SHARD_SIZE = 500
"""Pairs per matching task."""


def extract_on_cluster(
    spec: ClusterSpec | str,
    work: Path,
    image_dir: Path,
    sink: FeatureSink,
    detector: Detector,
    descriptor: Descriptor,
    max_side: int | None = None,
    image_list: Path | None = None,
    progress: bool = False,
    memory_budget: int | None = None,
    *,
    weights: Path | None = None,
    overwrite: bool = False,
    shard_size: int | None = None,
) -> ExtractReport:
    """:func:`giftcli.features.extraction.extract_features` on the cluster ``spec``; closes the
    sink (aborts it after an error or an interrupt).

    ``work`` is the output whose ``.shards`` folder holds the shards; ``weights`` the
    folder the descriptor was loaded from. Workers on the CPU default the memory budget
    to the memory they have. An image that fails is in the report's ``failed``, also
    when it made its task fail on every try.

    Raises:
        ImageError: ``image_dir`` holds no images (or the list names missing ones).
        ClusterError: see :func:`.engine.connect` and :class:`.engine.ShardRunner`.
    """
    spec = ClusterSpec.parse(spec) if isinstance(spec, str) else spec
    require_dask(spec)
    from .tasks import ExtractJob, extract_shard
    from .workers import DescriptorPlugin

    image_dir = Path(image_dir).absolute()
    report = ExtractReport()
    try:
        names = list_images(image_dir, image_list)
        if not names:
            raise ImageError(f"{image_dir}: no images found (looked for jpg, png, ppm, ...)")
        done = sink.done_names()
        report.skipped = [n for n in names if n in done]
        attrs = provenance(detector, descriptor, max_side)
        job = ExtractJob(str(image_dir), attrs, detector.config(), max_side, memory_budget)

        def merge(shard: Shard, record: dict, data: Path) -> None:
            failed = record["failed"]
            for name in shard.items:
                if name in failed:
                    report.failed[name] = failed[name]
                    logger.error("%s", failed[name])
            sink.put_file(data, record["stored"])  # (what the file holds, all of it)
            report.done.extend(n for n in shard.items if n not in failed)
            empty = set(record["empty"])
            for name in (n for n in shard.items if n in empty):
                report.empty.append(name)
                logger.warning("%s: no keypoints found; stored empty arrays", image_dir / name)

        plugin = DescriptorPlugin.of(descriptor, descriptor.device.type, weights)
        shards = make_shards(names, shard_size or EXTRACT_SHARD_SIZE, done)
        failed = run_shards(
            spec,
            work,
            attrs,
            extract_shard,
            job,
            shards,
            merge,
            plugin=plugin,
            overwrite=overwrite,
            progress=progress,
            label="extract",
        )
        for name, reason in failed.items():
            report.failed[name] = f"{image_dir / name}: {reason}"
            logger.error("%s", report.failed[name])
    except BaseException:
        sink.abort()
        raise
    sink.close()
    return report


def match_on_cluster(
    spec: ClusterSpec | str,
    work: Path,
    source: H5FeatureSource,
    pairs: list[Pair],
    sinks: list[MatchSink],
    config: MatchConfig | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
    *,
    overwrite: bool = False,
    shard_size: int | None = None,
) -> MatchReport:
    """:func:`giftcli.matching.match_pairs.match_pairs` on the cluster ``spec``: closes the
    sinks after a complete run (which verifies a database's pairs), aborts them after an
    error or an interrupt. ``work`` is the output whose ``.shards`` folder holds the
    shards; workers match on ``device`` too.

    Raises:
        ClusterError: pairs that failed on every try (after the sinks are closed: the
            rest is saved), and see :func:`.engine.connect`.
    """
    spec = ClusterSpec.parse(spec) if isinstance(spec, str) else spec
    require_dask(spec)
    from .tasks import MatchJob, match_shard

    config = config or MatchConfig()
    pairs = [sinks[0].stored_order(*p) for p in dedup_pairs(pairs)]
    report = MatchReport()
    try:
        done = {p for p in pairs if all(s.is_done(*p) for s in sinks)}
        report.skipped = len(done)
        attrs = match_provenance(source.attrs, config)
        job = MatchJob(str(source.path.absolute()), attrs, config, torch.device(device).type)

        def merge(shard: Shard, record: dict, data: Path) -> None:
            stored = [tuple(pair) for pair in record["pairs"]]  # what the file holds
            for sink in sinks:
                sink.put_file(data, stored)
            counts = dict(zip(stored, record["num_matches"], strict=True))
            report.num_matches.extend(counts[pair] for pair in shard.items)
            report.done += len(shard.items)

        shards = make_shards(pairs, shard_size or MATCH_SHARD_SIZE, done)
        failed = run_shards(
            spec,
            work,
            attrs,
            match_shard,
            job,
            shards,
            merge,
            overwrite=overwrite,
            progress=progress,
            label="match",
        )
    except BaseException:
        for sink in sinks:
            sink.abort()
        raise
    for sink in sinks:
        sink.close()
    if failed:
        for (name0, name1), reason in failed.items():
            logger.error("pair (%s, %s): %s", name0, name1, reason)
        raise ClusterError(
            f"{len(failed)} pair(s) failed on the cluster; the others are saved, and a "
            "rerun matches the failed ones again"
        )
    return report
