"""``gift match``: match the features of image pairs into a matches file or a database.

Features come from a :class:`giftcli.types.FeatureSource` (a features file,
:class:`giftcli.io.features_file.H5FeatureSource`, or a COLMAP database,
:class:`giftcli.io.colmap.source.ColmapFeatureSource`) and matches go to one or more
:class:`giftcli.types.MatchSink` (a matches file, written crash-safe and resumable; or
a database). Everything is checked before the first pair is matched, so bad input never
leaves a half-written output.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import torch

from .. import __version__
from ..io.colmap.schema import schema_kept
from ..io.colmap.sinks import ColmapMatchSink
from ..io.colmap.source import ColmapFeatureSource
from ..io.colmap.verification import VerificationOptions
from ..io.features_file import FeaturesError, H5FeatureSource
from ..io.match_input import FEATURE_PROVENANCE_KEYS, validate_match_input
from ..io.matches_file import H5MatchSink, MatchInputError
from ..runtime.devices import resolve_device
from ..runtime.progress import progress_bar
from ..types import Features, FeatureSource, MatchSink, Pair
from .mutual_nn import MatchConfig, mutual_nn_match
from .pairs import dedup_pairs, pairs_exhaustive, read_pairs

logger = logging.getLogger("giftcli")

FEATURE_CACHE_SIZE = 32
"""Images whose features are kept in memory while walking the pairs."""


def match_provenance(source_attrs: dict, config: MatchConfig) -> dict:
    """Root attributes of a matches file: the matcher and what its features were."""
    attrs = {k: source_attrs[k] for k in FEATURE_PROVENANCE_KEYS if k in source_attrs}
    attrs.update(gift_version=__version__, matcher="mutual-nn", matcher_config=config.to_json())
    return attrs


@dataclass
class MatchReport:
    """What one matching run did, and the outputs it wrote."""

    done: int = 0
    skipped: int = 0
    num_matches: list[int] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # image: why its pairs were not matched
    output: Path | None = None
    database: Path | None = None

    @property
    def median_matches(self) -> int:
        """The median number of matches of the pairs matched by this run (0 if none)."""
        counts = sorted(self.num_matches)
        return counts[len(counts) // 2] if counts else 0


def _read_checked(
    read: Callable[[str], Features], name: str, report: MatchReport
) -> Features | None:
    """An image's features, or None when they are unusable (then in ``report.failed``)."""
    if name in report.failed:
        return None
    try:
        return read(name)
    except FeaturesError as e:
        report.failed[name] = str(e)
        logger.error("%s", e)
        return None


def match_pairs(
    source: FeatureSource,
    pairs: list[Pair],
    sinks: list[MatchSink],
    config: MatchConfig | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
) -> MatchReport:
    """Mutual-NN match every pair not yet in all ``sinks``; closes the sinks, or aborts
    them after an error or an interrupt (no verification of a partial database). The
    pairs of an image whose features are unusable are left out and the image is in the
    report's ``failed``; the other pairs are matched.

    Call :func:`giftcli.io.match_input.validate_match_input` first: this function
    assumes the pairs fit.
    """
    config = config or MatchConfig()
    pairs = [sinks[0].stored_order(*p) for p in dedup_pairs(pairs)]
    report = MatchReport()
    todo = [p for p in pairs if not all(s.is_done(*p) for s in sinks)]
    report.skipped = len(pairs) - len(todo)
    if report.skipped:
        logger.info("%d of %d pairs already matched, skipping them", report.skipped, len(pairs))
    read = functools.lru_cache(maxsize=FEATURE_CACHE_SIZE)(source.read)
    try:
        with progress_bar(todo, "match", progress and bool(todo)) as bar:
            for name0, name1 in bar:
                features0 = _read_checked(read, name0, report)
                features1 = _read_checked(read, name1, report)
                if features0 is None or features1 is None:
                    continue
                matches0, scores0 = mutual_nn_match(
                    features0.descriptors, features1.descriptors, config, device
                )
                for sink in sinks:
                    if not sink.is_done(name0, name1):
                        sink.put(name0, name1, matches0, scores0)
                report.done += 1
                report.num_matches.append(int((matches0 >= 0).sum()))
    except BaseException:
        for sink in sinks:
            sink.abort()
        raise
    for sink in sinks:
        sink.close()
    return report


class MatchRun(Protocol):
    """What :func:`match` runs in the sinks it opened: :func:`match_pairs`, or a function
    with its arguments (:mod:`giftcli.dispatch` gives the cluster's)."""

    def __call__(
        self,
        source: FeatureSource,
        pairs: list[Pair],
        sinks: list[MatchSink],
        config: MatchConfig | None,
        device: torch.device | str,
        progress: bool,
    ) -> MatchReport: ...


def match(
    features: Path | None,
    output: Path | None = None,
    *,
    pairs: Path | list[Pair] | None = None,
    colmap_db: Path | None = None,
    colmap_schema: int | None = None,
    config: MatchConfig = MatchConfig(),
    descriptor: str | None = None,
    verification: VerificationOptions = VerificationOptions(),
    device: torch.device | str = "auto",
    overwrite: bool = False,
    progress: bool = False,
    run: MatchRun = match_pairs,
) -> MatchReport:
    """Match image pairs of a features file (or of the features in ``colmap_db``) into a
    matches file (``output``), the database, or both; a rerun resumes.

    Args:
        features: a features file; None reads the features of ``colmap_db``.
        output: the matches file (hloc layout).
        pairs: a pairs file, or the pairs themselves (default: every pair).
        colmap_db: a database with the features' images: the matches and their verified
            two-view geometries go into it (``verification`` says how).
        colmap_schema: the schema the database must have (3 or 4; default: its own).
        config: the mutual-NN settings (ratio test, maximum distance).
        descriptor: refuse features made with another descriptor.
        device: where the distances are computed.
        overwrite: rematch every pair and replace ``output``.
        run: what matches the pairs into the opened outputs (default: this process).

    Returns:
        The report, with the outputs it wrote (``output``, ``database``) and the images
        whose pairs were left out because their features are unusable (``failed``).

    Raises:
        ValueError: neither features nor a database, or no output.
        GiftError: features, pairs and outputs that do not fit (the message names the file).
    """
    if features is None and colmap_db is None:
        raise ValueError("give a features file, or a COLMAP database to match the features of")
    if output is None and colmap_db is None:
        raise ValueError("give an output: a matches file and/or a COLMAP database")
    if output is not None and features is not None and output.resolve() == features.resolve():
        raise MatchInputError(f"{output}: the matches would overwrite the features; choose another")
    device = resolve_device(device)
    with contextlib.ExitStack() as stack:
        if colmap_db is not None:
            # First in, last out: after every pycolmap connection below has closed.
            stack.enter_context(schema_kept(colmap_db, colmap_schema))
        if features is not None:
            source: FeatureSource = H5FeatureSource(features)
        else:
            source = ColmapFeatureSource(colmap_db)
            stack.callback(source.close)  # no pycolmap connection may outlive the command
        if isinstance(pairs, (str, Path)):
            pair_list, where = read_pairs(Path(pairs)), str(pairs)
        elif pairs is not None:
            pair_list, where = list(pairs), "the pairs"
        else:
            pair_list, where = pairs_exhaustive(source.names()), "the exhaustive pairs"
        shapes = validate_match_input(source, pair_list, where, descriptor)
        bad = {n: source.bad[n] for p in pair_list for n in p if n in source.bad}
        for reason in bad.values():
            logger.error("%s", reason)
        pair_list = [p for p in pair_list if p[0] not in bad and p[1] not in bad]
        sinks: list[MatchSink] = []
        with contextlib.ExitStack() as opened:  # a sink that fails to open aborts those before
            if output is not None:
                attrs = match_provenance(source.attrs, config)
                digests = source.digests(sorted({n for p in pair_list for n in p}))
                file_sink = H5MatchSink(output, attrs, overwrite=overwrite, digests=digests)
                sinks.append(file_sink)
                opened.callback(file_sink.abort)
            if colmap_db is not None:
                counts = {n: shapes[n][0] for p in pair_list for n in p}
                sinks.append(ColmapMatchSink(colmap_db, counts, verification))
            opened.pop_all()
        report = run(source, pair_list, sinks, config, device, progress)
    if output is not None and file_sink.stale:
        logger.info(
            "%s: %d pair(s) matched again: their images' keypoints changed since",
            output,
            len(file_sink.stale),
        )
    report.failed = {**bad, **report.failed}
    report.output, report.database = output, colmap_db
    return report
