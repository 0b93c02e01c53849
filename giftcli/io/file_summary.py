"""What a features file, matches file or COLMAP database holds (``gift info``): its kind,
provenance, and counts per image and per pair, read without loading any network.

A summary is a plain dict (JSON as it is); :func:`format_summary` prints it for people.
The file is recognised by its content, not its name: an SQLite file is a COLMAP database,
an HDF5 file whose groups hold ``keypoints`` a features file, one whose pair groups hold
``matches0`` a matches file.
"""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path

import h5py
import numpy as np

from ..runtime.errors import GiftError
from .colmap.database import read_db_attrs
from .colmap.schema import read_schema
from .h5_reading import list_h5_names, open_h5, read_attrs

SQLITE_MAGIC = b"SQLite format 3\x00"
KINDS = {"keypoints": "features", "matches0": "matches"}
"""The dataset that makes a group an image of a features file, or a pair of a matches file."""


class UnknownFileError(GiftError, ValueError):
    """A file that is none of the kinds :func:`summarize` knows."""


def spread(values: list[int]) -> dict[str, float] | None:
    """``{"min", "median", "max"}`` of a list of counts; None when empty."""
    if not values:
        return None
    array = np.asarray(values)
    return {"min": int(array.min()), "median": float(np.median(array)), "max": int(array.max())}


def summarize(path: Path) -> dict:
    """The summary of a features file, matches file or COLMAP database.

    Raises:
        UnknownFileError: no such file, or none of the three kinds.
        H5FileError: an HDF5 file that cannot be read.
        ColmapError: an SQLite file that is not a COLMAP database.
    """
    path = Path(path)
    if not path.is_file():
        raise UnknownFileError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(len(SQLITE_MAGIC))
    if head == SQLITE_MAGIC:
        return _database_summary(path)
    if not h5py.is_hdf5(path):
        raise UnknownFileError(
            f"{path}: neither HDF5 (features, matches) nor SQLite (COLMAP database)"
        )
    names = [n for n in list_h5_names(path) if n]  # "": datasets at the root
    with open_h5(path) as f:
        kind = next((KINDS[d] for n in names for d in KINDS if d in f[n]), None)
    if kind is None:
        raise UnknownFileError(f"{path}: an HDF5 file with no image or pair groups")
    return (_features_summary if kind == "features" else _matches_summary)(path, names)


def _features_summary(path: Path, names: list[str]) -> dict:
    keypoints, dims, sizes = [], set(), set()
    with open_h5(path) as f:
        for group in (f[n] for n in names if "keypoints" in f[n]):
            keypoints.append(int(group["keypoints"].shape[0]))
            if "descriptors" in group:
                dims.add(int(group["descriptors"].shape[0]))
            if "image_size" in group:
                sizes.add(tuple(int(v) for v in group["image_size"][()]))
    return {
        "kind": "features",
        "path": str(path),
        "provenance": read_attrs(path),
        "images": len(keypoints),
        "keypoints": sum(keypoints),
        "keypoints_per_image": spread(keypoints),
        "descriptor_dims": sorted(dims),
        "image_sizes": [f"{w}x{h}" for w, h in sorted(sizes)][:10],
        "distinct_image_sizes": len(sizes),
    }


def _matches_summary(path: Path, names: list[str]) -> dict:
    per_pair: list[int] = []
    per_image: dict[str, int] = {}
    with_digests = 0
    with open_h5(path) as f:
        for name in (n for n in names if "matches0" in f[n]):
            group = f[name]
            count = int(np.count_nonzero(group["matches0"][()] >= 0))
            per_pair.append(count)
            with_digests += "keypoints_sha1" in group
            for image in name.rsplit("/", 1):
                per_image[image] = per_image.get(image, 0) + count
    return {
        "kind": "matches",
        "path": str(path),
        "provenance": read_attrs(path),
        "pairs": len(per_pair),
        "pairs_with_keypoint_digests": with_digests,
        "images": len(per_image),
        "matches": sum(per_pair),
        "matches_per_pair": spread(per_pair),
        "matches_per_image": spread(list(per_image.values())),
    }


def _database_summary(path: Path) -> dict:
    schema = read_schema(path)
    if schema is None:
        raise UnknownFileError(f"{path}: an SQLite file without COLMAP's images table")

    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as con:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}

        def rows(table: str) -> list[int]:
            """The ``rows`` column of a table of per-image or per-pair blobs ([] without it)."""
            return (
                [r[0] for r in con.execute(f"SELECT rows FROM {table}")] if table in tables else []
            )

        cameras = con.execute("SELECT COUNT(*) FROM cameras").fetchone()[0]
        images = con.execute("SELECT COUNT(*) FROM images").fetchone()[0]
        keypoints = rows("keypoints")
        matches = [n for n in rows("matches") if n > 0]
        verified = [n for n in rows("two_view_geometries") if n > 0]
    return {
        "kind": "colmap database",
        "path": str(path),
        "schema": str(schema),
        "provenance": read_db_attrs(path),
        "cameras": cameras,
        "images": images,
        "images_with_keypoints": len(keypoints),
        "keypoints": sum(keypoints),
        "keypoints_per_image": spread(keypoints),
        "matched_pairs": len(matches),
        "matches": sum(matches),
        "matches_per_pair": spread(matches),
        "verified_pairs": len(verified),
        "inliers": sum(verified),
        "inliers_per_pair": spread(verified),
    }


def format_summary(summary: dict) -> str:
    """The summary as aligned ``key: value`` lines, the provenance indented under it."""
    lines = []
    for key, value in summary.items():
        label = key.replace("_", " ")
        if isinstance(value, dict) and set(value) == {"min", "median", "max"}:
            value = f"min {value['min']}, median {value['median']:g}, max {value['max']}"
        if key == "provenance":
            lines.append(f"{label}:" + ("" if value else " none (not written by gift)"))
            lines += [f"  {k}: {v}" for k, v in value.items()]
            continue
        if isinstance(value, list):
            value = ", ".join(str(v) for v in value) or "-"
        lines.append(f"{label}: {'-' if value is None else value}")
    return "\n".join(lines)
