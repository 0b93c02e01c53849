"""Features and matches files in hloc's HDF5 layout: reading, and the sources and sinks
of ``gift extract`` and ``gift match``.

Features file (one group per image name; a ``/`` in the name nests groups)::

    /<name>/keypoints    (N, 2) float32, pixel-centre convention (top-left centre = 0, 0)
    /<name>/descriptors  (D, N) float32, L2-normalised (hloc's D x N orientation)
    /<name>/scores       (N,)   float32
    /<name>/image_size   (2,)   int64, (W, H) of the original image

Matches file (one group per unordered pair, hloc's ``names_to_pair``)::

    /<name0 with / -> ->/<name1 with / -> ->/matches0          (N0,) int32, -1 = none
    /<name0 with / -> ->/<name1 with / -> ->/matching_scores0  (N0,) float32

Root attributes carry provenance (gift version, detector, descriptor, model, sha256).
Both files are written by :class:`giftcli.io.staged_h5.StagedH5Writer`, crash-safe and
resumable.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..runtime.errors import GiftError, listing
from ..types import Features, Pair
from .staged_h5 import StagedH5Writer, list_h5_names, open_h5, read_attrs


class NotInFileError(GiftError, KeyError):
    """An image or pair that a features or matches file does not hold."""

    def __str__(self) -> str:
        return str(self.args[0])


class MatchInputError(GiftError, ValueError):
    """Features, pairs or matches that do not fit together; the message names the file."""


def pair_key_part(name: str) -> str:
    """An image name as one level of hloc's pair key: its ``/`` made ``-``."""
    return name.replace("/", "-")


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's pair key: ``name0/name1`` with the slashes inside names made ``-``."""
    return f"{pair_key_part(name0)}/{pair_key_part(name1)}"


def read_features(path: Path, name: str) -> Features:
    """Read one image's features from a features file.

    Raises:
        NotInFileError: ``name`` is not in the file (a ``KeyError``).
        H5FileError: the file cannot be read.
    """
    for _, features in iter_features(path, [name]):
        return features
    raise AssertionError("unreachable")


def iter_features(path: Path, names: list[str]) -> Iterator[tuple[str, Features]]:
    """``(name, features)`` of each of ``names`` from a features file opened once.

    Raises:
        NotInFileError: a name is not in the file (a ``KeyError``).
        H5FileError: the file cannot be read.
    """
    with open_h5(path) as f:
        for name in names:
            if name not in f:
                raise NotInFileError(f"{path}: no features for image {name!r}")
            g = f[name]
            w, h = g["image_size"][()].astype(np.int64)
            yield (
                name,
                Features(
                    keypoints=g["keypoints"][()].astype(np.float32),
                    descriptors=g["descriptors"][()].T.astype(np.float32),
                    scores=g["scores"][()].astype(np.float32),
                    image_size=(int(w), int(h)),
                ),
            )


def features_datasets(features: Features) -> dict[str, np.ndarray]:
    """The datasets of one image group (hloc's orientation, D x N descriptors)."""
    descriptors = np.asarray(features.descriptors, np.float32)
    dim = descriptors.shape[1] if descriptors.ndim == 2 else 0
    return {
        "keypoints": np.asarray(features.keypoints, np.float32).reshape(-1, 2),
        "descriptors": np.ascontiguousarray(descriptors.reshape(-1, dim).T),
        "scores": np.asarray(features.scores, np.float32).reshape(-1),
        "image_size": np.asarray(features.image_size, np.int64).reshape(2),
    }


def matches0_to_pairs(matches0: np.ndarray) -> np.ndarray:
    """hloc's (N0,) ``matches0`` (-1 = none) as (M, 2) int64 ``[idx0, idx1]`` index pairs."""
    idx0 = np.flatnonzero(matches0 >= 0)
    return np.stack([idx0, matches0[idx0]], 1).astype(np.int64)


def iter_matches0(path: Path, pairs: list[Pair]) -> Iterator[tuple[Pair, np.ndarray, np.ndarray]]:
    """``(pair, matches0, matching_scores0)`` of each of ``pairs`` as a matches file
    stores it (under ``names_to_pair(*pair)``, in that order), the file opened once.

    Raises:
        NotInFileError: a pair is not in the file in that order (a ``KeyError``).
        H5FileError: the file cannot be read.
    """
    with open_h5(path) as f:
        for pair in pairs:
            key = names_to_pair(*pair)
            if key not in f:
                raise NotInFileError(f"{path}: no matches for pair {pair!r}")
            yield pair, f[key]["matches0"][()], f[key]["matching_scores0"][()]


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as ``(M, 2)`` int indices ``[idx0, idx1]`` and their scores.

    The pair is looked up in either order; a reversed entry is flipped.

    Raises:
        NotInFileError: the pair is not in the file (a ``KeyError``).
        H5FileError: the file cannot be read.
    """
    with open_h5(path) as f:
        for key, flip in (
            (names_to_pair(name0, name1), False),
            (names_to_pair(name1, name0), True),
        ):
            if key in f:
                m0 = f[key]["matches0"][()].astype(np.int64)
                s0 = f[key]["matching_scores0"][()].astype(np.float32)
                pairs = matches0_to_pairs(m0)
                return (pairs[:, ::-1].copy() if flip else pairs), s0[m0 >= 0]
    raise NotInFileError(f"{path}: no matches for pair ({name0!r}, {name1!r})")


def read_pair_matches(
    matches: Path, name0: str, name1: str, num_keypoints: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_matches`, with the indices checked against the keypoints.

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


def read_match_pairs(matches: Path, names: list[str]) -> list[Pair]:
    """The pairs stored in a matches file, as image names from ``names``.

    Raises:
        MatchInputError: an entry names an image that is not in ``names``.
    """
    by_key = {pair_key_part(n): n for n in names}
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


class H5FeatureSource:
    """Features from a features file (the :class:`giftcli.types.FeatureSource` of
    ``gift match``)."""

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


class H5FeatureSink:
    """Features into a features file, crash-safe and resumable (the
    :class:`giftcli.types.FeatureSink` of ``gift extract -o``)."""

    def __init__(self, path: Path, attrs: dict, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.writer = StagedH5Writer(path, attrs, overwrite=overwrite, unit="image")

    def done_names(self) -> set[str]:
        return self.writer.done_names()

    def put(self, name: str, features: Features) -> None:
        self.writer.put(name, features_datasets(features))

    def put_file(self, source: Path, names: list[str]) -> None:
        """Put the images ``names``, all that the features file ``source`` (a finished
        shard) holds, at once (:meth:`giftcli.io.staged_h5.StagedH5Writer.put_file`)."""
        self.writer.put_file(source, names)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


class H5MatchSink:
    """Matches into a matches file, one entry per unordered pair (the
    :class:`giftcli.types.MatchSink` of ``gift match -o``)."""

    def __init__(self, path: Path, attrs: dict, overwrite: bool = False) -> None:
        self.path = Path(path)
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

    def put_file(self, source: Path, pairs: list[Pair]) -> None:
        """Put the ``pairs``, all that the matches file ``source`` (a finished shard,
        keyed as this sink keys them) holds, at once
        (:meth:`giftcli.io.staged_h5.StagedH5Writer.put_file`)."""
        keys = [names_to_pair(name0, name1) for name0, name1 in pairs]
        self.writer.put_file(source, keys)
        self._done.update(keys)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()
