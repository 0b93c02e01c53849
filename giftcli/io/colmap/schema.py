"""COLMAP database schemas: which one a database has, and writing COLMAP 3.x's.

gift writes a database in one of two schemas (``--colmap-schema``):

- **3**: COLMAP 3.x's tables, column for column as COLMAP 3.8's ``database_creator``
  makes them (:data:`SCHEMA3_TABLES`): cameras, images (with the pose-prior columns),
  keypoints, descriptors (no type column), matches and two_view_geometries. COLMAP 3.x
  reads it, and so does pycolmap 4.x, which upgrades such a database in place as soon
  as it opens it: it adds its rig, frame and pose-prior tables and the columns
  ``descriptors.type`` and ``two_view_geometries.camera1/camera2``, and leaves the rest
  as it was (COLMAP 3.8 still reads the result). gift works on a schema-3 database with
  pycolmap and then gives it back COLMAP 3.x's tables only (:func:`schema_kept`).
- **4**: pycolmap 4.x's tables, with rigs and frames and without the pose-prior columns
  of ``images``, which COLMAP 3.x needs: COLMAP 3.8 cannot open it.

An existing database is schema 3 when its ``images`` table has the pose-prior columns,
else schema 4. Python's sqlite3 and pycolmap bundle different SQLite libraries that must
not use one file at the same time, so everything here runs while no pycolmap connection
to the database is open.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ...runtime.errors import GiftError

SCHEMAS = (3, 4)
DEFAULT_SCHEMA = 3
"""For new databases: the one both COLMAP 3.x (what distributions ship) and pycolmap 4.x read."""

SCHEMA3_USER_VERSION = 3800
"""``PRAGMA user_version`` of a database made by COLMAP 3.8 (its version number)."""

PRIOR_COLUMNS = ("prior_qw", "prior_qx", "prior_qy", "prior_qz", "prior_tx", "prior_ty", "prior_tz")

SCHEMA3_TABLES = """
CREATE TABLE cameras (
    camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    model INTEGER NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    params BLOB,
    prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (
    image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    name TEXT NOT NULL UNIQUE,
    camera_id INTEGER NOT NULL,
    prior_qw REAL,
    prior_qx REAL,
    prior_qy REAL,
    prior_qz REAL,
    prior_tx REAL,
    prior_ty REAL,
    prior_tz REAL,
    CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647),
    FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE UNIQUE INDEX index_name ON images(name);
CREATE TABLE keypoints (
    image_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    data BLOB,
    FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE descriptors (
    image_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    data BLOB,
    FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE matches (
    pair_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    data BLOB);
CREATE TABLE two_view_geometries (
    pair_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    data BLOB,
    config INTEGER NOT NULL,
    F BLOB,
    E BLOB,
    H BLOB,
    qvec BLOB,
    tvec BLOB);
"""
"""COLMAP 3.8's tables (``colmap database_creator``; the test suite compares them)."""

SCHEMA3_COLUMNS = {
    "cameras": ("camera_id", "model", "width", "height", "params", "prior_focal_length"),
    "images": ("image_id", "name", "camera_id", *PRIOR_COLUMNS),
    "keypoints": ("image_id", "rows", "cols", "data"),
    "descriptors": ("image_id", "rows", "cols", "data"),
    "matches": ("pair_id", "rows", "cols", "data"),
    "two_view_geometries": (
        *("pair_id", "rows", "cols", "data", "config"),
        *("F", "E", "H", "qvec", "tvec"),
    ),
}
PYCOLMAP_TABLES = ("rigs", "rig_sensors", "frames", "frame_data", "pose_priors")
"""The tables pycolmap 4.x adds; every other table (gift's provenance) is kept."""


class ColmapError(GiftError, ValueError):
    """A database or intrinsics file that cannot be used; the message names the file."""


def remove_database(path: Path) -> None:
    """Delete a database file with its SQLite write-ahead log and shared-memory files."""
    for suffix in ("", "-wal", "-shm", "-journal"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def replace_database(source: Path, target: Path) -> None:
    """Move a closed database over ``target``; a stale log of the old one must not stay."""
    for suffix in ("-wal", "-shm", "-journal"):
        Path(f"{target}{suffix}").unlink(missing_ok=True)
    os.replace(source, target)


def colmap_version(user_version: int) -> str | None:
    """The COLMAP version a ``user_version`` stands for: 3800 is 3.8, 4020100 is 4.2.1."""
    v = user_version
    if v >= 1_000_000:
        return f"{v // 1_000_000}.{v // 10_000 % 100}.{v // 100 % 100}"
    if 1000 <= v < 10_000 and v % 100 == 0:
        return f"{v // 1000}.{v // 100 % 10}"
    return None


@dataclass(frozen=True)
class DatabaseSchema:
    """The schema of an existing database, and the ``user_version`` COLMAP left in it
    (the version number of the COLMAP whose tables it last got)."""

    schema: int
    user_version: int

    def __str__(self) -> str:
        tables = "COLMAP 3.x tables" if self.schema == 3 else "pycolmap 4.x tables"
        version = colmap_version(self.user_version)
        made = f" = COLMAP {version}" if version else ""
        return f"schema {self.schema} ({tables}; user_version {self.user_version}{made})"


def _columns(con: sqlite3.Connection, table: str, schema: str = "main") -> list[str]:
    return [row[1] for row in con.execute(f"PRAGMA {schema}.table_info({table})")]


def read_schema(database: Path) -> DatabaseSchema | None:
    """The schema of ``database``; None when there is no database there yet (no file,
    or no ``images`` table).

    Raises:
        ColmapError: the file is not an SQLite database.
    """
    database = Path(database)
    if not database.is_file():
        return None
    try:
        with contextlib.closing(sqlite3.connect(database)) as con:
            columns = _columns(con, "images")
            user_version = con.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.DatabaseError as e:
        raise ColmapError(f"{database}: not a COLMAP database ({e})") from e
    if not columns:
        return None
    return DatabaseSchema(3 if set(PRIOR_COLUMNS) <= set(columns) else 4, user_version)


def resolve_schema(database: Path, chosen: int | None = None, overwrite: bool = False) -> int:
    """The schema to work in: an existing database's own (``chosen`` must fit it), else
    ``chosen``, else :data:`DEFAULT_SCHEMA`. With ``overwrite`` the database is new.

    Raises:
        ColmapError: the database has the other schema (the message names both).
    """
    if chosen is not None and chosen not in SCHEMAS:
        raise ColmapError(f"{database}: unknown schema {chosen}; choose from {list(SCHEMAS)}")
    found = None if overwrite else read_schema(database)
    if found is None:
        return chosen or DEFAULT_SCHEMA
    if chosen is not None and chosen != found.schema:
        raise ColmapError(
            f"{database}: the database is {found}, not the schema {chosen} chosen "
            f"(--colmap-schema {chosen}); choose {found.schema} to work on it"
        )
    return found.schema


def create_schema3(database: Path) -> None:
    """Create a new, empty schema-3 database (pycolmap may open it: see the module doc)."""
    with contextlib.closing(sqlite3.connect(database)) as con, con:
        con.executescript(SCHEMA3_TABLES)
        con.execute(f"PRAGMA user_version = {SCHEMA3_USER_VERSION}")


def _is_pure_schema3(con: sqlite3.Connection) -> bool:
    tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    return not tables & set(PYCOLMAP_TABLES) and all(
        tuple(_columns(con, table)) == columns for table, columns in SCHEMA3_COLUMNS.items()
    )


def rewrite_as_schema3(database: Path) -> None:
    """Give a closed database COLMAP 3.x's tables only, keeping every id, blob and
    verified geometry, the pose priors of a schema-3 ``images`` table, and tables that
    are neither COLMAP's nor pycolmap's (gift's provenance). Rigs, frames and descriptor
    types are dropped; columns the database lacks (the pose priors of schema 4) are NULL.
    Nothing happens to a database that is schema 3 already; else it is rebuilt beside
    itself and renamed over, so a failure leaves it as it was.

    Raises:
        ColmapError: a database that lacks a table COLMAP 3.x needs.
    """
    database = Path(database)
    if not database.is_file():
        return
    with contextlib.closing(sqlite3.connect(database)) as con:
        if _is_pure_schema3(con):
            return
    tmp = database.with_name(f"{database.name}.schema3-{os.getpid()}")
    remove_database(tmp)
    try:
        create_schema3(tmp)
        with contextlib.closing(sqlite3.connect(tmp)) as con:
            con.execute("ATTACH DATABASE ? AS old", (str(database),))
            for table, columns in SCHEMA3_COLUMNS.items():
                old = set(_columns(con, table, "old"))
                picked = [c if c in old else "NULL" for c in columns]
                con.execute(
                    f"INSERT INTO main.{table} ({', '.join(columns)}) "
                    f"SELECT {', '.join(picked)} FROM old.{table}"
                )
            kept = con.execute(
                "SELECT name, sql FROM old.sqlite_master WHERE type='table' AND name NOT IN "
                f"({', '.join('?' * (len(SCHEMA3_COLUMNS) + len(PYCOLMAP_TABLES) + 1))})",
                (*SCHEMA3_COLUMNS, *PYCOLMAP_TABLES, "sqlite_sequence"),
            ).fetchall()
            for name, sql in kept:
                con.execute(sql)
                con.execute(f"INSERT INTO main.{name} SELECT * FROM old.{name}")
            con.commit()
            con.execute("DETACH DATABASE old")
        replace_database(tmp, database)
    except sqlite3.Error as e:
        raise ColmapError(f"{database}: cannot be given COLMAP 3.x's tables ({e})") from e
    finally:
        remove_database(tmp)


@contextlib.contextmanager
def schema_kept(
    database: Path, chosen: int | None = None, overwrite: bool = False
) -> Iterator[int]:
    """Work on ``database`` with pycolmap in the schema :func:`resolve_schema` gives
    (yielded); afterwards, also when the work failed, the database there gets COLMAP
    3.x's tables only back if it is schema 3 (:func:`rewrite_as_schema3`). Enter it
    before any pycolmap connection to the database opens, so that it ends after they
    all closed.

    Raises:
        ColmapError: the database has the other schema than ``chosen``.
    """
    schema = resolve_schema(database, chosen, overwrite)
    try:
        yield schema
    finally:
        found = read_schema(database)
        if found is not None and found.schema == 3:
            rewrite_as_schema3(database)
