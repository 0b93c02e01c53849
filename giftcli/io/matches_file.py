"""Matches files in hloc's HDF5 layout: read and checked in one place, and written by
``gift match``.

Layout (one group per unordered pair, hloc's ``names_to_pair``)::

    /<name0 with / -> ->/<name1 with / -> ->/matches0          (N0,) int32, -1 = none
    /<name0 with / -> ->/<name1 with / -> ->/matching_scores0  (N0,) float32
    /<name0 with / -> ->/<name1 with / -> ->/keypoints_sha1    (2,) bytes (gift's)

Root attributes say what was matched (the features' provenance, the matcher). gift adds
``keypoints_sha1``, the :func:`giftcli.io.features_file.keypoints_digest` of each image's
keypoints when the pair was matched: a pair whose images were extracted again since is
matched again by ``gift match`` and refused, by name, where matches are read. hloc's
readers ignore the extra dataset. Every read is checked: ``matches0`` one index per
keypoint of the first image, each -1 or a keypoint of the second, finite scores.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..runtime.errors import GiftError, listing
from ..types import Pair
from .features_file import NotInFileError, keypoints_digest
from .h5_reading import open_h5
from .staged_h5 import StagedH5Writer

DIGESTS = "keypoints_sha1"
"""The dataset of a pair that records its images' keypoints (see module doc)."""


class MatchInputError(GiftError, ValueError):
    """Features, pairs or matches that do not fit together; the message names the file."""


def pair_key_part(name: str) -> str:
    """An image name as one level of hloc's pair key: its ``/`` made ``-``."""
    return name.replace("/", "-")


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's pair key: ``name0/name1`` with the slashes inside names made ``-``."""
    return f"{pair_key_part(name0)}/{pair_key_part(name1)}"


def matches0_to_pairs(matches0: np.ndarray) -> np.ndarray:
    """hloc's (N0,) ``matches0`` (-1 = none) as (M, 2) int64 ``[idx0, idx1]`` index pairs."""
    idx0 = np.flatnonzero(matches0 >= 0)
    return np.stack([idx0, matches0[idx0]], 1).astype(np.int64)


def _entry(path: Path, f: h5py.File, key: str, pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    """``(matches0, matching_scores0)`` of one stored pair, their shapes and values checked."""
    group = f[key]
    where = f"{path}: pair ({pair[0]}, {pair[1]})"
    if not isinstance(group, h5py.Group) or not all(
        isinstance(group.get(k), h5py.Dataset) for k in ("matches0", "matching_scores0")
    ):
        raise MatchInputError(f"{where}: no matches0 and matching_scores0 datasets")
    m0, s0 = group["matches0"][()], group["matching_scores0"][()]
    if m0.ndim != 1 or m0.dtype.kind not in "iu":
        raise MatchInputError(f"{where}: matches0 is {m0.dtype} {m0.shape}, expected (N0,) ints")
    if s0.shape != m0.shape or s0.dtype.kind not in "fiu" or not np.isfinite(s0).all():
        raise MatchInputError(f"{where}: matching_scores0 are not {len(m0)} finite numbers")
    if len(m0) and m0.min() < -1:
        raise MatchInputError(f"{where}: matches0 holds {int(m0.min())} (-1 means no match)")
    return m0.astype(np.int64), s0.astype(np.float32)


def _stored_digests(path: Path, f: h5py.File, key: str, pair: Pair) -> tuple[str, str] | None:
    """The keypoints digests a pair records (None where it records none, as hloc's)."""
    group = f[key]
    if DIGESTS not in group:
        return None
    stored = group[DIGESTS]
    if not isinstance(stored, h5py.Dataset) or stored.shape != (2,) or stored.dtype.kind != "S":
        raise MatchInputError(f"{path}: pair ({pair[0]}, {pair[1]}): {DIGESTS} is not two digests")
    first, second = (v.decode(errors="replace") for v in stored[()])
    return first, second


def iter_matches0(path: Path, pairs: list[Pair]) -> Iterator[tuple[Pair, np.ndarray, np.ndarray]]:
    """``(pair, matches0, matching_scores0)`` of each of ``pairs`` as a matches file
    stores it (under ``names_to_pair(*pair)``, in that order), the file opened once;
    shapes and values checked, not yet against the keypoints.

    Raises:
        NotInFileError: a pair is not in the file in that order (a ``KeyError``).
        MatchInputError: its datasets are unusable.
        H5FileError: the file cannot be read.
    """
    with open_h5(path) as f:
        for pair in pairs:
            key = names_to_pair(*pair)
            if key not in f:
                raise NotInFileError(f"{path}: no matches for pair {pair!r}")
            yield (pair, *_entry(path, f, key, pair))


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as ``(M, 2)`` int indices ``[idx0, idx1]`` and their scores.

    The pair is looked up in either order; a reversed entry is flipped. Shapes and
    values are checked (:func:`read_pair_matches` checks them against the keypoints).

    Raises:
        NotInFileError: the pair is not in the file (a ``KeyError``).
        MatchInputError: its datasets are unusable.
        H5FileError: the file cannot be read.
    """
    idx, scores, _ = _read_pair(path, name0, name1)
    return idx, scores


def _read_pair(
    path: Path, name0: str, name1: str
) -> tuple[np.ndarray, np.ndarray, tuple[Pair, int, tuple[str, str] | None]]:
    """:func:`read_matches` plus the pair as stored, its ``len(matches0)`` and its
    keypoints digests (in the stored order)."""
    with open_h5(path) as f:
        for pair in ((name0, name1), (name1, name0)):
            key = names_to_pair(*pair)
            if key in f:
                m0, s0 = _entry(path, f, key, pair)
                idx = matches0_to_pairs(m0)
                if pair != (name0, name1):
                    idx = idx[:, ::-1].copy()
                return idx, s0[m0 >= 0], (pair, len(m0), _stored_digests(path, f, key, pair))
    raise NotInFileError(f"{path}: no matches for pair ({name0!r}, {name1!r})")


def read_pair_matches(
    matches: Path, name0: str, name1: str, keypoints: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_matches`, checked against the ``keypoints`` of the two images they
    should have been made from: one ``matches0`` entry per keypoint of the pair's first
    image as stored, indices in range, and the same keypoints digests where the file
    records them.

    Raises:
        MatchInputError: the pair is missing, unusable, or from other features.
    """
    try:
        idx, scores, (stored, length, stored_digests) = _read_pair(matches, name0, name1)
    except NotInFileError as e:
        raise MatchInputError(str(e)) from e
    where = f"{matches}: pair ({name0}, {name1})"
    again = "matches from other features? rerun gift match"
    counts = {name0: len(keypoints[0]), name1: len(keypoints[1])}
    for side, name in enumerate((name0, name1)):
        if len(idx) and idx[:, side].max() >= counts[name]:
            raise MatchInputError(
                f"{where}: index {int(idx[:, side].max())} but {name} has {counts[name]} "
                f"keypoints ({again})"
            )
    if length != counts[stored[0]]:
        raise MatchInputError(
            f"{where}: {length} matches0 entries for the {counts[stored[0]]} keypoints "
            f"of {stored[0]} ({again})"
        )
    if stored_digests is not None:
        now = {name0: keypoints_digest(keypoints[0]), name1: keypoints_digest(keypoints[1])}
        stale = [n for n, d in zip(stored, stored_digests, strict=True) if d != now[n]]
        if stale:
            raise MatchInputError(
                f"{where}: matched from other keypoints of {', '.join(stale)} than the "
                "features file holds (extracted again since?); rerun gift match"
            )
    return idx, scores


def read_match_pairs(matches: Path, names: list[str]) -> list[Pair]:
    """The pairs stored in a matches file, as image names from ``names``.

    Raises:
        MatchInputError: an entry names an image that is not in ``names``, or is not a
            pair group with ``matches0``.
    """
    by_key = {pair_key_part(n): n for n in names}
    pairs, unknown = [], []
    with open_h5(matches) as f:
        for key0, group in f.items():
            if not isinstance(group, h5py.Group):
                raise MatchInputError(
                    f"{matches}: a dataset {key0!r} at the root: not a matches file in hloc's "
                    "layout (one group per pair)"
                )
            for key1, entry in group.items():
                if not isinstance(entry, h5py.Group) or "matches0" not in entry:
                    raise MatchInputError(f"{matches}: pair ({key0}, {key1}): no matches0 dataset")
                if key0 in by_key and key1 in by_key:
                    pairs.append((by_key[key0], by_key[key1]))
                else:
                    unknown.append(f"{key0}/{key1}")
    if unknown:
        raise MatchInputError(
            f"{matches}: {len(unknown)} pair(s) name images not in the features file: "
            f"{listing(unknown)}"
        )
    return pairs


def check_pair_keys(names: list[str], where: Path) -> None:
    """Refuse names that hloc's pair keys cannot tell apart (``a/b`` vs ``a-b``).

    Raises:
        MatchInputError: two names collide.
    """
    keys = Counter(pair_key_part(n) for n in names)
    clashes = sorted(n for n in names if keys[pair_key_part(n)] > 1)
    if clashes:
        raise MatchInputError(
            f"{where}: image names that become the same hloc pair key: {listing(clashes)}"
        )


class H5MatchSink:
    """Matches into a matches file, one entry per unordered pair (the
    :class:`giftcli.types.MatchSink` of ``gift match -o``).

    Args:
        digests: ``{name: keypoints digest}`` of the images to be matched: each pair
            stores its two, and a stored pair whose digests differ (or that has none) is
            not done (it is matched again). None: stored pairs are done as they are.
    """

    def __init__(
        self,
        path: Path,
        attrs: dict,
        overwrite: bool = False,
        digests: dict[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.writer = StagedH5Writer(path, attrs, overwrite=overwrite, unit="pair")
        self.digests = digests
        self._done = self.writer.done_values(DIGESTS)
        self.stale: set[str] = set()

    def stored_order(self, name0: str, name1: str) -> Pair:
        """The pair in the order the file holds it, if it does (else as given)."""
        return (name1, name0) if names_to_pair(name1, name0) in self._done else (name0, name1)

    def is_done(self, name0: str, name1: str) -> bool:
        pair = self.stored_order(name0, name1)
        key = names_to_pair(*pair)
        if key not in self._done:
            return False
        if self.digests is None:
            return True
        stored = self._done[key]
        now = [self.digests[n] for n in pair]
        if stored is not None and [v.decode(errors="replace") for v in stored] == now:
            return True
        self.stale.add(key)
        return False

    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
        datasets = {
            "matches0": np.asarray(matches0, np.int32),
            "matching_scores0": np.asarray(scores0, np.float32),
        }
        key = names_to_pair(name0, name1)
        self._done[key] = None
        if self.digests is not None:
            digests = np.array([self.digests[name0].encode(), self.digests[name1].encode()])
            datasets[DIGESTS] = self._done[key] = digests
        self.writer.put(key, datasets)

    def put_file(self, source: Path, pairs: list[Pair]) -> None:
        """Put the ``pairs``, all that the matches file ``source`` (a finished shard,
        keyed as this sink keys them) holds, at once
        (:meth:`giftcli.io.staged_h5.StagedH5Writer.put_file`)."""
        keys = [names_to_pair(name0, name1) for name0, name1 in pairs]
        self.writer.put_file(source, keys)
        with open_h5(source) as f:
            for key in keys:
                self._done[key] = f[key][DIGESTS][()] if DIGESTS in f[key] else None

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()
