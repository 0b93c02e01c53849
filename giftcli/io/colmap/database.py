"""COLMAP databases (pycolmap 4.x) as gift writes and reads them: opening one, gift's
provenance table, and the rows of cameras, rigs, frames, images, keypoints and
descriptors in COLMAP's conventions.

- Keypoints are shifted by +0.5: COLMAP puts the centre of the top-left pixel at
  (0.5, 0.5), gift (like hloc and OpenCV) at (0, 0).
- One rig per camera (the camera is its reference sensor) and one frame per image
  (COLMAP 3.x's schema has neither: :mod:`giftcli.io.colmap.schema` drops them).
- Descriptors: SIFT as COLMAP's own uint8, ``clip(round(512 x), 0, 255)``, which COLMAP's
  matchers accept; learned float descriptors as raw float32 bytes (type UNDEFINED in
  schema 4, which has a type column), which gift reads back and COLMAP's matchers cannot
  use (match them with ``gift match --database``); the provenance says which
  descriptor is stored.
- The provenance attributes of a gift features file are kept in an extra table
  ``gift_attributes`` that COLMAP ignores.

pycolmap is imported lazily: only these COLMAP paths need it.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from pathlib import Path

import numpy as np

from .schema import ColmapError

ATTRS_TABLE = "gift_attributes"
SIFT = "sift"
"""The descriptor name that stands for COLMAP's own SIFT (provenance ``descriptor``)."""

SIFT_BYTES = 128
"""Width of a COLMAP SIFT descriptor row (uint8)."""


# Python's sqlite3 and pycolmap bundle different SQLite libraries; using both on one
# file at the same time breaks SQLite's locking (closing one drops the other's POSIX
# locks) and corrupts the database. So the table is only touched while no pycolmap
# connection to the file is open.


def read_db_attrs(database: Path) -> dict:
    """The gift provenance attributes stored in a database ({} when there are none).

    Raises:
        ColmapError: the file is not an SQLite database.
    """
    try:
        with contextlib.closing(sqlite3.connect(database)) as con:
            exists = con.execute(
                "SELECT name FROM sqlite_master WHERE type='table' AND name=?", (ATTRS_TABLE,)
            ).fetchone()
            rows = con.execute(f"SELECT key, value FROM {ATTRS_TABLE}").fetchall() if exists else []
    except sqlite3.DatabaseError as e:
        raise ColmapError(f"{database}: not a COLMAP database ({e})") from e
    return {key: json.loads(value) for key, value in rows}


def write_db_attrs(database: Path, attrs: dict) -> None:
    with contextlib.closing(sqlite3.connect(database)) as con, con:
        con.execute(
            f"CREATE TABLE IF NOT EXISTS {ATTRS_TABLE} (key TEXT PRIMARY KEY NOT NULL, value TEXT)"
        )
        con.executemany(
            f"INSERT OR REPLACE INTO {ATTRS_TABLE} (key, value) VALUES (?, ?)",
            [(k, json.dumps(v)) for k, v in attrs.items() if v is not None],
        )


def open_database(database: Path):
    """Open an existing COLMAP database (``pycolmap.Database``).

    Raises:
        ColmapError: no such file, or not a database.
    """
    import pycolmap

    database = Path(database)
    if not database.is_file():
        raise ColmapError(f"{database}: no such database")
    try:
        return pycolmap.Database.open(str(database))
    except Exception as e:  # noqa: BLE001 - pycolmap raises bare RuntimeError
        raise ColmapError(f"{database}: not a COLMAP database ({e})") from e


def write_camera_and_rig(db, camera) -> tuple[int, int]:
    """Write a camera and the rig that has it as reference sensor -> (camera_id, rig_id)."""
    import pycolmap

    camera_id = db.write_camera(camera)
    camera.camera_id = camera_id
    rig = pycolmap.Rig()
    rig.add_ref_sensor(camera.sensor_id)
    return camera_id, db.write_rig(rig)


def write_image_and_frame(db, name: str, camera_id: int, rig_id: int) -> int:
    """Write an image and its one-image frame of rig ``rig_id`` -> image_id."""
    import pycolmap

    image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
    frame = pycolmap.Frame()
    frame.rig_id = rig_id
    frame.add_data_id(db.read_image(image_id).data_id)
    db.write_frame(frame)
    return image_id


def to_colmap_keypoints(keypoints: np.ndarray) -> np.ndarray:
    """(N, 2) gift keypoints (pixel centre at 0) -> COLMAP's convention (centre at 0.5)."""
    return (np.asarray(keypoints, np.float32).reshape(-1, 2) + 0.5).astype(np.float32)


def encode_descriptors(descriptor: str, descriptors: np.ndarray):
    """(N, D) float descriptors -> ``pycolmap.FeatureDescriptors`` (see module doc)."""
    import pycolmap

    desc = np.asarray(descriptors, np.float32)
    if descriptor == SIFT:
        data = np.clip(np.round(512.0 * desc), 0, 255).astype(np.uint8)
        return pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, data)
    data = np.ascontiguousarray(desc).view(np.uint8).reshape(len(desc), 4 * desc.shape[1])
    return pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.UNDEFINED, data)


def decode_descriptors(descriptor: str, stored) -> np.ndarray:
    """``pycolmap.FeatureDescriptors`` of ``descriptor`` (the provenance's name; ``sift``
    for COLMAP's own), as :func:`encode_descriptors` wrote them -> (N, D) float32; SIFT
    comes back L2-normalised. Decoded by name, not by the stored type: a schema-3
    database has no type column (pycolmap reads every row there as SIFT).

    Raises:
        ColmapError: rows of a width that ``descriptor`` cannot have (no file named).
    """
    data = np.asarray(stored.data)
    if descriptor == SIFT:
        if data.shape[1] != SIFT_BYTES:
            raise ColmapError(f"SIFT descriptors of {data.shape[1]} bytes, not {SIFT_BYTES}")
        desc = data.astype(np.float32) / 512.0
        return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    if data.shape[1] % 4:
        raise ColmapError(f"{descriptor} descriptors of {data.shape[1]} bytes, not float32 rows")
    return np.ascontiguousarray(data).view(np.float32).reshape(len(data), -1).copy()
