"""Features files in hloc's HDF5 layout: read and checked in one place, and written by
``gift extract``.

Layout (one group per image name; a ``/`` in the name nests groups)::

    /<name>/keypoints    (N, 2) float32, pixel-centre convention (top-left centre = 0, 0)
    /<name>/descriptors  (D, N) float32, L2-normalised (hloc's D x N orientation)
    /<name>/scores       (N,)   float32
    /<name>/image_size   (2,)   int64, (W, H) of the original image

Root attributes carry provenance (gift version, detector, descriptor, model, sha256).
Every read is checked (:meth:`giftcli.types.Features.problem`): shapes, finite values,
keypoints inside the image, and unit-length descriptors where gift wrote the file; a bad
image is a :class:`FeaturesError` that names the file and the image. A file of hloc's (no
``gift_version`` attribute) is read as an input; ``gift extract`` never adds to one
(:class:`giftcli.io.staged_h5.StagedH5Writer`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..runtime.errors import GiftError
from ..types import Features
from .h5_reading import gift_written, list_h5_names, open_h5, read_attrs
from .staged_h5 import StagedH5Writer

DATASETS = ("keypoints", "descriptors", "scores", "image_size")
"""What every image group holds (more datasets are allowed and ignored)."""


class NotInFileError(GiftError, KeyError):
    """An image or pair that a features or matches file does not hold."""

    def __str__(self) -> str:
        return str(self.args[0])


class FeaturesError(GiftError, ValueError):
    """One image's features that cannot be used; the message names the file and image."""


def keypoints_digest(keypoints: np.ndarray) -> str:
    """A short digest of one image's keypoints (as float32): what a matches file records
    of the features it was matched from."""
    data = np.ascontiguousarray(keypoints, np.float32)
    return hashlib.sha1(data.tobytes()).hexdigest()[:16]


def _group_shape(path: Path, f: h5py.File, name: str) -> tuple[int, int]:
    """``(num_keypoints, descriptor_dim)`` of an image group from its dataset shapes."""
    group = f.get(name)
    if not isinstance(group, h5py.Group):
        raise NotInFileError(f"{path}: no features for image {name!r}")
    missing = [k for k in DATASETS if not isinstance(group.get(k), h5py.Dataset)]
    if missing:
        raise FeaturesError(f"{path}: image {name}: no {', '.join(missing)} dataset")
    shapes = {k: group[k].shape for k in DATASETS}
    if len(shapes["descriptors"]) != 2:
        raise FeaturesError(
            f"{path}: image {name}: descriptors have shape {shapes['descriptors']}, expected (D, N)"
        )
    if len(shapes["keypoints"]) != 2 or shapes["image_size"] != (2,):
        raise FeaturesError(
            f"{path}: image {name}: keypoints {shapes['keypoints']} and image_size "
            f"{shapes['image_size']}, expected (N, 2) and (2,)"
        )
    for key in DATASETS:
        if group[key].dtype.kind not in "fiu":
            raise FeaturesError(f"{path}: image {name}: {key} are {group[key].dtype}, not numbers")
    dim, count = shapes["descriptors"]
    return int(shapes["keypoints"][0]), int(dim) if count else 0


def _read_group(path: Path, f: h5py.File, name: str, unit_norm: bool) -> Features:
    """One image's features, checked (:meth:`Features.problem`)."""
    _group_shape(path, f, name)
    g = f[name]
    size = g["image_size"][()]
    features = Features(
        keypoints=g["keypoints"][()].astype(np.float32),
        descriptors=g["descriptors"][()].T.astype(np.float32),
        scores=g["scores"][()].astype(np.float32),
        image_size=(int(size[0]), int(size[1])) if np.isfinite(size).all() else (0, 0),
    )
    problem = features.problem(unit_norm)
    if problem:
        raise FeaturesError(f"{path}: image {name}: {problem}")
    return features


def read_features(path: Path, name: str) -> Features:
    """Read one image's features from a features file, checked.

    Raises:
        NotInFileError: ``name`` is not in the file (a ``KeyError``).
        FeaturesError: its features are unusable (the message says why).
        H5FileError: the file cannot be read.
    """
    for _, features in iter_features(path, [name]):
        return features
    raise AssertionError("unreachable")


def iter_features(path: Path, names: list[str]) -> Iterator[tuple[str, Features]]:
    """``(name, features)`` of each of ``names`` from a features file opened once, each
    checked as :func:`read_features` checks it.

    Raises:
        NotInFileError, FeaturesError, H5FileError: as :func:`read_features`.
    """
    with open_h5(path) as f:
        unit_norm = gift_written(dict(f.attrs))
        for name in names:
            yield name, _read_group(path, f, name, unit_norm)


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


class H5FeatureSource:
    """Features from a features file (the :class:`giftcli.types.FeatureSource` of
    ``gift match``). Images whose datasets do not have the layout's shapes are in
    :attr:`bad` (name: reason) and not in :meth:`shapes`; :meth:`read` checks values.

    Raises:
        FeaturesError: a missing file, not HDF5, or not in hloc's layout (a dataset at
            the root).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FeaturesError(f"{self.path}: no such features file")
        if not h5py.is_hdf5(self.path):
            raise FeaturesError(f"{self.path}: not an HDF5 features file")
        self.attrs = read_attrs(self.path)
        self._names = list_h5_names(self.path)
        if "" in self._names:
            raise FeaturesError(
                f"{self.path}: a dataset at the root: not a features file in hloc's layout "
                "(one group per image)"
            )
        self.bad: dict[str, str] = {}
        self._shapes: dict[str, tuple[int, int]] | None = None

    def names(self) -> list[str]:
        return list(self._names)

    def shapes(self) -> dict[str, tuple[int, int]]:
        """``{name: (num_keypoints, descriptor_dim)}`` of the images whose datasets have
        the layout's shapes; the others go to :attr:`bad`."""
        if self._shapes is None:
            self._shapes = {}
            with open_h5(self.path) as f:
                for name in self._names:
                    try:
                        self._shapes[name] = _group_shape(self.path, f, name)
                    except FeaturesError as e:
                        self.bad[name] = str(e)
        return dict(self._shapes)

    def digests(self, names: list[str]) -> dict[str, str]:
        """:func:`keypoints_digest` of each of ``names``."""
        with open_h5(self.path) as f:
            return {n: keypoints_digest(f[n]["keypoints"][()]) for n in names}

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
