"""Reading HDF5 files with clear errors: a missing, foreign, truncated or corrupt file is
an :class:`H5FileError` that names it, wherever in the reading HDF5 notices."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from ..runtime.errors import GiftError


class H5FileError(GiftError, ValueError):
    """An HDF5 file (or staging folder) that cannot be read; the message names it."""


@contextlib.contextmanager
def open_h5(path: Path) -> Iterator[h5py.File]:
    """Open an HDF5 file for reading, as a context; HDF5's own errors while it is read
    (a file truncated or corrupt past its header) come out as :class:`H5FileError`.

    Raises:
        H5FileError: a missing file, not an HDF5 file, or a truncated or corrupt one.
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        if not path.is_file():
            reason = "no such file"
        elif not h5py.is_hdf5(path):
            reason = "not an HDF5 file"
        else:
            reason = f"cannot read this HDF5 file, truncated or corrupt? ({e})"
        raise H5FileError(f"{path}: {reason}") from e
    try:
        with f:
            yield f
    except GiftError:
        raise
    except (OSError, RuntimeError, KeyError) as e:  # h5py's errors for a damaged file
        raise H5FileError(f"{path}: cannot read this HDF5 file, truncated or corrupt? ({e})") from e


def list_h5_names(path: Path) -> list[str]:
    """Names of all groups that hold datasets (nested names returned whole), sorted."""
    names: set[str] = set()

    def visit(name: bytes, info: h5py.h5o.ObjInfo) -> None:  # no Python object per item
        if info.type == h5py.h5o.TYPE_DATASET:
            names.add(name.decode().rpartition("/")[0])

    with open_h5(path) as f:
        h5py.h5o.visit(f.id, visit, info=True)
    return sorted(names)


def read_attrs(path: Path) -> dict:
    """Root attributes of a gift HDF5 file as plain Python values."""
    with open_h5(path) as f:
        return {k: _plain(v) for k, v in f.attrs.items()}


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def gift_written(attrs: dict) -> bool:
    """Whether a file's root attributes say gift wrote it (a ``gift_version``)."""
    return "gift_version" in attrs
