"""``gift match``: match the features of image pairs into a matches file or a database.

Features come from a :class:`FeatureSource` (an hloc features file here, a COLMAP
database in :mod:`giftcli.io.colmap.database`) and matches go to one or more
:class:`MatchSink` (the hloc matches file here, written crash-safe and resumable
by :class:`giftcli.io.hdf5.StagedH5Writer`; or a database). Everything is checked
before the first pair is matched, so bad input never leaves a half-written output.
"""

from __future__ import annotations

import functools
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import h5py
import numpy as np
import torch

from .. import __version__
from ..io.hdf5 import (
    Features,
    NotInFileError,
    StagedH5Writer,
    list_h5_names,
    names_to_pair,
    open_h5,
    read_attrs,
    read_features,
    read_matches,
)
from ..runtime.errors import GiftError
from ..runtime.progress import progress_bar
from .mutual_nn import MatchConfig, mutual_nn_match
from .pairs import Pair, dedup_pairs

logger = logging.getLogger("giftcli")

FEATURE_PROVENANCE_KEYS = (
    "descriptor",
    "descriptor_dim",
    "weights_sha256",
    "detector",
    "detector_config",
    "resize_max",
)
"""Features-file attributes copied into a matches file: they say what was matched."""

FEATURE_CACHE_SIZE = 32
"""Images whose features are kept in memory while walking the pairs."""


class MatchInputError(GiftError, ValueError):
    """Features, pairs or matches that do not fit together; the message names the file."""


class FeatureSource(Protocol):
    """Where features are read from."""

    path: Path
    attrs: dict

    def names(self) -> list[str]: ...
    def shapes(self) -> dict[str, tuple[int, int]]: ...
    def read(self, name: str) -> Features: ...


class MatchSink(Protocol):
    """Where matches go; :meth:`close` ends a complete run, :meth:`abort` one stopped by
    an error or an interrupt (keeping what is finished, doing no more work)."""

    def is_done(self, name0: str, name1: str) -> bool: ...
    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None: ...
    def close(self) -> None: ...
    def abort(self) -> None: ...


class H5FeatureSource:
    """Features from an hloc-layout features file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MatchInputError(f"{self.path}: no such features file")
        if not h5py.is_hdf5(self.path):
            raise MatchInputError(f"{self.path}: not an HDF5 features file")
        self.attrs = read_attrs(self.path)
        self._names = list_h5_names(self.path)

    def names(self) -> list[str]:
        return list(self._names)

    def shapes(self) -> dict[str, tuple[int, int]]:
        """``{name: (num_keypoints, descriptor_dim)}`` read from the dataset shapes."""
        out = {}
        with open_h5(self.path) as f:
            for name in self._names:
                group = f[name]
                if "descriptors" not in group or "keypoints" not in group:
                    raise MatchInputError(
                        f"{self.path}: image {name!r} lacks keypoints or descriptors"
                    )
                dim, count = group["descriptors"].shape
                out[name] = (int(group["keypoints"].shape[0]), int(dim) if count else 0)
        return out

    def read(self, name: str) -> Features:
        return read_features(self.path, name)


class H5MatchSink:
    """Matches into an hloc-layout matches file, one entry per unordered pair."""

    def __init__(self, path: Path, attrs: dict, overwrite: bool = False) -> None:
        self.writer = StagedH5Writer(path, attrs, overwrite=overwrite, unit="pair")
        self._done = self.writer.done_names()

    def is_done(self, name0: str, name1: str) -> bool:
        return (
            names_to_pair(name0, name1) in self._done or names_to_pair(name1, name0) in self._done
        )

    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
        self._done.add(names_to_pair(name0, name1))
        self.writer.put(
            names_to_pair(name0, name1),
            {
                "matches0": np.asarray(matches0, np.int32),
                "matching_scores0": np.asarray(scores0, np.float32),
            },
        )

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


def match_provenance(source_attrs: dict, config: MatchConfig) -> dict:
    """Root attributes of a matches file: the matcher and what its features were."""
    attrs = {k: source_attrs[k] for k in FEATURE_PROVENANCE_KEYS if k in source_attrs}
    attrs.update(gift_version=__version__, matcher="mutual-nn", matcher_config=config.to_json())
    return attrs


def _listing(items: list[str], limit: int = 10) -> str:
    more = f" (and {len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def check_pair_keys(names: list[str], where: Path) -> None:
    """Refuse names that hloc's pair keys cannot tell apart (``a/b`` vs ``a-b``).

    Raises:
        MatchInputError: two names collide.
    """
    keys = Counter(n.replace("/", "-") for n in names)
    clashes = sorted(n for n in names if keys[n.replace("/", "-")] > 1)
    if clashes:
        raise MatchInputError(
            f"{where}: image names that become the same hloc pair key: {_listing(clashes)}"
        )


def validate_match_input(
    source: FeatureSource,
    pairs: list[Pair],
    pairs_where: str,
    expected_descriptor: str | None = None,
) -> dict[str, tuple[int, int]]:
    """Check that ``pairs`` can be matched from ``source``; returns its :meth:`shapes`.

    Raises:
        MatchInputError: pairs naming images the source lacks (all listed), features of
            another descriptor than ``expected_descriptor``, or images whose descriptor
            dimension differs from the file's.
    """
    descriptor = source.attrs.get("descriptor")
    if expected_descriptor is not None and descriptor != expected_descriptor:
        raise MatchInputError(
            f"{source.path}: holds {descriptor!r} descriptors, expected {expected_descriptor!r}"
        )
    shapes = source.shapes()
    missing = sorted({n for pair in pairs for n in pair if n not in shapes})
    if missing:
        raise MatchInputError(
            f"{pairs_where}: {len(missing)} image(s) not in {source.path}: {_listing(missing)}"
        )
    used = sorted({n for pair in pairs for n in pair})
    dims = {n: shapes[n][1] for n in used if shapes[n][0] > 0}
    expected_dim = source.attrs.get("descriptor_dim")
    if expected_dim is None and dims:
        expected_dim = Counter(dims.values()).most_common(1)[0][0]
    odd = [f"{n} ({d})" for n, d in dims.items() if d != expected_dim]
    if odd:
        raise MatchInputError(
            f"{source.path}: descriptor dimension {expected_dim} expected, "
            f"but these images differ: {_listing(odd)}"
        )
    check_pair_keys(used, source.path)
    return shapes


@dataclass
class MatchReport:
    """What one matching run did."""

    done: int = 0
    skipped: int = 0
    num_matches: list[int] = field(default_factory=list)


def match_pairs(
    source: FeatureSource,
    pairs: list[Pair],
    sinks: list[MatchSink],
    config: MatchConfig | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
) -> MatchReport:
    """Mutual-NN match every pair not yet in all ``sinks``; closes the sinks, or aborts
    them after an error or an interrupt (no verification of a partial database).

    Call :func:`validate_match_input` first: this function assumes the pairs fit.
    """
    config = config or MatchConfig()
    pairs = dedup_pairs(pairs)
    report = MatchReport()
    todo = [p for p in pairs if not all(s.is_done(*p) for s in sinks)]
    report.skipped = len(pairs) - len(todo)
    if report.skipped:
        logger.info("%d of %d pairs already matched, skipping them", report.skipped, len(pairs))
    read = functools.lru_cache(maxsize=FEATURE_CACHE_SIZE)(source.read)
    try:
        with progress_bar(todo, "match", progress and bool(todo)) as bar:
            for name0, name1 in bar:
                matches0, scores0 = mutual_nn_match(
                    read(name0).descriptors, read(name1).descriptors, config, device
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


def read_match_pairs(matches: Path, names: list[str]) -> list[Pair]:
    """The pairs stored in an hloc matches file, as image names from ``names``.

    Raises:
        MatchInputError: an entry names an image that is not in ``names``.
    """
    by_key = {n.replace("/", "-"): n for n in names}
    pairs, unknown = [], []
    with open_h5(matches) as f:
        for key0, group in f.items():
            if not isinstance(group, h5py.Group):
                continue
            for key1, entry in group.items():
                if not isinstance(entry, h5py.Group) or "matches0" not in entry:
                    continue
                if key0 in by_key and key1 in by_key:
                    pairs.append((by_key[key0], by_key[key1]))
                else:
                    unknown.append(f"{key0}/{key1}")
    if unknown:
        raise MatchInputError(
            f"{matches}: {len(unknown)} pair(s) name images not in the features file: "
            f"{_listing(unknown)}"
        )
    return pairs


def check_same_features(matches_attrs: dict, features_attrs: dict, matches: Path) -> None:
    """Refuse a matches file made from other features than ``features_attrs`` describe.

    Raises:
        MatchInputError: a provenance key differs.
    """
    for key in FEATURE_PROVENANCE_KEYS:
        if (
            key in matches_attrs
            and key in features_attrs
            and matches_attrs[key] != features_attrs[key]
        ):
            raise MatchInputError(
                f"{matches}: made from features with {key}={matches_attrs[key]!r}, "
                f"but the features file has {features_attrs[key]!r}"
            )


def read_pair_matches(
    matches: Path, name0: str, name1: str, num_keypoints: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`giftcli.io.hdf5.read_matches`, with the indices checked against the keypoints.

    Raises:
        MatchInputError: the pair is missing, or an index is out of range.
    """
    try:
        idx, scores = read_matches(matches, name0, name1)
    except NotInFileError as e:
        raise MatchInputError(str(e)) from e
    for side, (name, count) in enumerate(zip((name0, name1), num_keypoints, strict=True)):
        if len(idx) and idx[:, side].max() >= count:
            raise MatchInputError(
                f"{matches}: pair ({name0}, {name1}) has index {int(idx[:, side].max())} "
                f"but {name} has {count} keypoints (matches from other features?)"
            )
    return idx, scores
