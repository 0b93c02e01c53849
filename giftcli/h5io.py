"""hloc-layout HDF5 files: crash-safe, resumable writing and the public readers.

Features file (one group per image name; a ``/`` in the name nests groups)::

    /<name>/keypoints    (N, 2) float32, pixel-centre convention (top-left centre = 0, 0)
    /<name>/descriptors  (D, N) float32, L2-normalised (hloc's D x N orientation)
    /<name>/scores       (N,)   float32
    /<name>/image_size   (2,)   int64, (W, H) of the original image

Matches file (one group per unordered pair, hloc's ``names_to_pair``)::

    /<name0 with / -> ->/<name1 with / -> ->/matches0          (N0,) int32, -1 = none
    /<name0 with / -> ->/<name1 with / -> ->/matching_scores0  (N0,) float32

Root attributes carry provenance (gift version, detector, descriptor, model, sha256).

Crash safety: items are first *staged*, each as its own atomically renamed ``.npz``
in ``<output>.staging/``; a commit copies the old output to a temporary file, adds
the staged items and atomically replaces the output. A kill at any moment leaves the
output either as it was or complete, and a rerun commits what was staged. Commits come
after ``commit_every`` items or half as many items as the output holds, whichever is
more, so the copies cost time linear in the output's final size.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .atomic import atomic_write_text

logger = logging.getLogger("giftcli")


class OutputMismatchError(ValueError):
    """An existing output was written with other settings than the current run."""


def list_h5_names(path: Path) -> list[str]:
    """Names of all groups that hold datasets (nested names returned whole), sorted."""
    names: set[str] = set()

    def visit(_: str, obj: h5py.HLObject) -> None:
        if isinstance(obj, h5py.Dataset):
            names.add(obj.parent.name.strip("/"))

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return sorted(names)


def read_attrs(path: Path) -> dict:
    """Root attributes of a gift HDF5 file as plain Python values."""
    with h5py.File(path, "r") as f:
        return {k: _plain(v) for k, v in f.attrs.items()}


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


@dataclass
class Features:
    """One image's features, in the API orientation (descriptors are (N, D))."""

    keypoints: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, D) float32
    scores: np.ndarray  # (N,) float32
    image_size: np.ndarray  # (2,) int64, (W, H)


def read_features(path: Path, name: str) -> Features:
    """Read one image's features from a features file.

    Raises:
        KeyError: ``name`` is not in the file.
    """
    with h5py.File(path, "r") as f:
        if name not in f:
            raise KeyError(f"{path}: no features for image {name!r}")
        g = f[name]
        return Features(
            keypoints=g["keypoints"][()].astype(np.float32),
            descriptors=g["descriptors"][()].T.astype(np.float32),
            scores=g["scores"][()].astype(np.float32),
            image_size=g["image_size"][()].astype(np.int64),
        )


def features_datasets(
    keypoints: np.ndarray, descriptors: np.ndarray, scores: np.ndarray, image_size
) -> dict[str, np.ndarray]:
    """The datasets of one image group, from API-orientation arrays."""
    dim = descriptors.shape[1] if descriptors.ndim == 2 else 0
    return {
        "keypoints": np.asarray(keypoints, np.float32).reshape(-1, 2),
        "descriptors": np.ascontiguousarray(np.asarray(descriptors, np.float32).reshape(-1, dim).T),
        "scores": np.asarray(scores, np.float32).reshape(-1),
        "image_size": np.asarray(image_size, np.int64).reshape(2),
    }


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's pair key: ``name0/name1`` with the slashes inside names made ``-``."""
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as ``(M, 2)`` int indices ``[idx0, idx1]`` and their scores.

    The pair is looked up in either order; a reversed entry is flipped.

    Raises:
        KeyError: the pair is not in the file.
    """
    with h5py.File(path, "r") as f:
        for key, flip in (
            (names_to_pair(name0, name1), False),
            (names_to_pair(name1, name0), True),
        ):
            if key in f:
                m0 = f[key]["matches0"][()].astype(np.int64)
                s0 = f[key]["matching_scores0"][()].astype(np.float32)
                valid = np.flatnonzero(m0 >= 0)
                pairs = np.stack([valid, m0[valid]], 1)
                return (pairs[:, ::-1].copy() if flip else pairs), s0[valid]
    raise KeyError(f"{path}: no matches for pair ({name0!r}, {name1!r})")


class StagedH5Writer:
    """Resumable, crash-safe writer of groups into one HDF5 file (see module doc).

    Args:
        path: the output file.
        attrs: root attributes describing how the content was made. An existing
            output (or staging folder) with different values for these keys is an
            error unless ``overwrite``.
        overwrite: start afresh: existing content and staged work are discarded
            (the old output stays in place until the first commit).
        commit_every: commit after this many staged items at least (and after half
            the output's item count once that is larger).
    """

    def __init__(
        self, path: Path, attrs: dict, overwrite: bool = False, commit_every: int = 500
    ) -> None:
        self.path = Path(path)
        self.stage = self.path.with_name(self.path.name + ".staging")
        self.attrs = {k: v for k, v in attrs.items() if v is not None}
        self.commit_every = commit_every
        self._since_commit = 0
        self._committed = 0  # items in the output
        for stale in self.path.parent.glob(self.path.name + ".tmp-*"):
            stale.unlink()
        meta_path = self.stage / "meta.json"
        if overwrite and self.stage.exists():
            shutil.rmtree(self.stage)
        if meta_path.is_file():
            meta = json.loads(meta_path.read_text())
            self._check_same(meta["attrs"], f"staged work in {self.stage}")
            self.fresh = meta["fresh"]
            if not self.fresh and self.path.exists():
                self._committed = len(list_h5_names(self.path))
        else:
            self.fresh = overwrite or not self.path.exists()
            if not self.fresh:
                self._check_same(read_attrs(self.path), str(self.path))
                self._committed = len(list_h5_names(self.path))
            self.stage.mkdir(parents=True, exist_ok=True)
            self._write_meta()

    def _write_meta(self) -> None:
        meta = {"attrs": self.attrs, "fresh": self.fresh}
        atomic_write_text(self.stage / "meta.json", json.dumps(meta))

    def _check_same(self, existing: dict, where: str) -> None:
        for key, value in self.attrs.items():
            if key in ("gift_version",):
                continue
            if key in existing and existing[key] != value:
                raise OutputMismatchError(
                    f"{where} was made with {key}={existing[key]!r}, not {value!r}; "
                    "pass --overwrite or choose another output"
                )

    def done_names(self) -> set[str]:
        """Names already in the output (unless starting afresh) or staged."""
        done = set()
        if not self.fresh and self.path.exists():
            done.update(list_h5_names(self.path))
        for f in self.stage.glob("*.npz"):
            with np.load(f) as z:
                done.add(str(z["__name__"]))
        return done

    def put(self, name: str, datasets: dict[str, np.ndarray]) -> None:
        """Stage one group (durably; it reaches the output at the next commit)."""
        digest = hashlib.sha1(name.encode()).hexdigest()
        target = self.stage / f"{digest}.npz"
        tmp = self.stage / f"{digest}.npz.tmp"  # not "*.npz": a torn write is never read
        with open(tmp, "wb") as f:
            np.savez(f, __name__=np.array(name), **datasets)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        self._since_commit += 1
        if self._since_commit >= max(self.commit_every, self._committed // 2):
            self.commit()

    def commit(self) -> None:
        """Merge staged groups into the output atomically."""
        staged = sorted(self.stage.glob("*.npz"))
        tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        keep_old = not self.fresh and self.path.exists()
        committed = self._committed if keep_old else 0
        if keep_old:
            shutil.copyfile(self.path, tmp)
        with h5py.File(tmp, "a" if tmp.exists() else "w") as f:
            for key, value in self.attrs.items():
                f.attrs[key] = value
            for sf in staged:
                with np.load(sf) as z:
                    name = str(z["__name__"])
                    if name in f:
                        del f[name]
                    else:
                        committed += 1
                    group = f.create_group(name)
                    for key in z.files:
                        if key != "__name__":
                            group.create_dataset(key, data=z[key])
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self.fresh, self._committed = False, committed
        self._write_meta()
        for sf in staged:
            sf.unlink()
        self._since_commit = 0

    def close(self) -> None:
        """Final commit; removes the staging folder."""
        self.commit()
        shutil.rmtree(self.stage, ignore_errors=True)
