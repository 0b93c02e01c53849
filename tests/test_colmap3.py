"""COLMAP 3.x databases (schema 3): gift's tables are COLMAP 3.8's, COLMAP 3.8's own
mapper reconstructs the demo scene from a database gift wrote, gift matches a database
made by COLMAP 3.8's feature extractor, and a database keeps its schema (or is refused,
naming both). The checks that run the ``colmap`` binary need Debian's package, which
``make test`` installs; they skip, saying so, without it."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import (
    database_tables,
    has_only_colmap3_tables,
    pose_errors,
    sift_features_and_matches,
)

from giftcli.cli import cli
from giftcli.evaluation.ground_truth import read_colmap_model
from giftcli.io.colmap.schema import (
    SCHEMA3_USER_VERSION,
    ColmapError,
    read_schema,
    resolve_schema,
    rewrite_as_schema3,
    schema_kept,
)
from giftcli.io.colmap.source import ColmapFeatureSource
from giftcli.io.features_file import H5FeatureSource
from giftcli.sfm.colmap_import import import_colmap
from giftcli.sfm.reconstruction import reconstruct

DEMO_SCENE = Path(__file__).resolve().parents[1] / "benchmarks" / "demo_scene"
COLMAP_ENV = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}  # no display needed


@pytest.fixture(scope="session")
def colmap3() -> str:
    """The ``colmap`` binary, if it is COLMAP 3.x (Debian 12's package is 3.8)."""
    binary = shutil.which("colmap")
    if binary is None:
        pytest.skip(
            "no `colmap` binary: `make test` installs Debian's colmap package with apt-get "
            "(as root or with password-less sudo); else `apt-get install colmap` by hand"
        )
    banner = run_colmap(binary, "help").splitlines()[0]
    if not re.match(r"COLMAP 3\.", banner):
        pytest.skip(f"{binary} is {banner!r}, not COLMAP 3.x, whose database these checks are for")
    return binary


def run_colmap(binary: str, *args: object) -> str:
    result = subprocess.run(
        [binary, *map(str, args)], capture_output=True, text=True, env=COLMAP_ENV, timeout=300
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def colmap_mapper(binary: str, database: Path, output: Path) -> dict:
    """``colmap mapper`` (2 threads) -> the poses of its first model, ``{name: PosedImage}``."""
    output.mkdir()
    run_colmap(
        binary, "mapper", "--database_path", database, "--image_path", DEMO_SCENE / "images",
        "--output_path", output, "--Mapper.num_threads", 2,
    )  # fmt: skip
    assert sorted(p.name for p in output.iterdir()) == ["0"]  # one model
    return read_colmap_model(output / "0")


def gift(*args: object, ok: bool = True):
    result = CliRunner().invoke(cli, [str(a) for a in args], prog_name="gift")
    assert result.exit_code == (0 if ok else 1), result.output + repr(result.exception)
    assert "Traceback" not in result.output
    return result


def table_rows(database: Path, table: str, columns: str = "*") -> list[tuple]:
    with contextlib.closing(sqlite3.connect(database)) as con:
        return con.execute(f"SELECT {columns} FROM {table} ORDER BY 1").fetchall()


@pytest.fixture(scope="module")
def demo_matches(tmp_path_factory: pytest.TempPathFactory):
    """``(features.h5, matches.h5, intrinsics.txt)`` of the 8-view demo scene: 1024 DoG
    keypoints with SIFT, exhaustive mutual-NN matches, the true cameras."""
    out = tmp_path_factory.mktemp("demo")
    features, matches = sift_features_and_matches(DEMO_SCENE / "images", out, 1024)
    intrinsics = out / "intrinsics.txt"
    intrinsics.write_text(
        "".join(
            f"{c.name} {c.model} {c.width} {c.height} {' '.join(map(str, c.params))}\n"
            for c in read_colmap_model(DEMO_SCENE / "sparse").values()
        )
    )
    return features, matches, intrinsics


def test_schema3_tables_are_those_of_colmap_3(colmap3, demo_matches, tmp_path):
    colmaps = tmp_path / "colmap.db"
    run_colmap(colmap3, "database_creator", "--database_path", colmaps)
    features, matches, _ = demo_matches
    ours = tmp_path / "gift.db"
    import_colmap(features, matches, ours, schema=3)

    def layout(database: Path) -> tuple:
        with contextlib.closing(sqlite3.connect(database)) as con:
            tables = {
                name: con.execute(f"PRAGMA table_info({name})").fetchall()
                for name in database_tables(database)
                if name != "gift_attributes"
            }
            indexes = con.execute(
                "SELECT name, tbl_name FROM sqlite_master WHERE type='index' AND sql IS NOT NULL"
            ).fetchall()
            return tables, sorted(indexes), con.execute("PRAGMA user_version").fetchone()

    # Column names, types, NOT NULL, defaults and keys; the name index; user_version 3800.
    assert layout(ours) == layout(colmaps)
    assert layout(ours)[2] == (SCHEMA3_USER_VERSION,)


def test_colmap3_mapper_reconstructs_a_gift_database_at_the_true_poses(
    colmap3, demo_matches, tmp_path
):
    features, matches, intrinsics = demo_matches
    database = tmp_path / "db.db"
    gift("import-colmap", features, matches, "--database", database, "--intrinsics", intrinsics,
         "-q")  # fmt: skip
    assert has_only_colmap3_tables(database)  # the default schema
    estimated = colmap_mapper(colmap3, database, tmp_path / "sparse")
    truth = read_colmap_model(DEMO_SCENE / "sparse")
    assert sorted(estimated) == sorted(truth)  # every image registered
    # As tests/test_reconstruct.py asks of `gift reconstruct` with known intrinsics.
    for name, (rotation_error, centre_error) in pose_errors(estimated, truth).items():
        assert rotation_error < 0.3 and centre_error < 0.01, name


def test_gift_matches_and_reconstructs_a_colmap3_feature_extractor_database(colmap3, tmp_path):
    database = tmp_path / "colmap.db"
    run_colmap(
        colmap3, "feature_extractor", "--database_path", database,
        "--image_path", DEMO_SCENE / "images", "--SiftExtraction.use_gpu", 0,
        "--SiftExtraction.num_threads", 2, "--SiftExtraction.max_num_features", 2048,
    )  # fmt: skip
    assert read_schema(database).user_version == SCHEMA3_USER_VERSION
    with schema_kept(database, 3):
        source = ColmapFeatureSource(database)  # COLMAP's SIFT, read as gift reads its own
        shapes = source.shapes()
        source.close()
    assert source.attrs["descriptor"] == "sift" and len(shapes) == 8
    assert {dim for _, dim in shapes.values()} == {128} and min(n for n, _ in shapes.values()) > 500
    assert has_only_colmap3_tables(database)

    result = gift("match", "--database", database, "--colmap-schema", 3)
    assert "matched 28 pair(s)" in result.output
    assert has_only_colmap3_tables(database)  # still COLMAP 3.8's database
    assert read_schema(database).user_version == SCHEMA3_USER_VERSION
    geometries = table_rows(database, "two_view_geometries", "config, rows")
    # Cameras without a known focal length: UNCALIBRATED (3), or planar / panoramic (4-6).
    assert len(geometries) == 28 and all(3 <= c <= 6 and n > 15 for c, n in geometries)

    truth = read_colmap_model(DEMO_SCENE / "sparse")
    for estimated in (
        colmap_mapper(colmap3, database, tmp_path / "sparse"),
        read_colmap_model(
            reconstruct(database, DEMO_SCENE / "images", tmp_path / "gift", num_threads=2).output
        ),  # fmt: skip
    ):
        assert sorted(estimated) == sorted(truth)
        # Unknown intrinsics, a camera per image: as tests/test_reconstruct.py asks then.
        for name, (rotation_error, centre_error) in pose_errors(estimated, truth).items():
            assert rotation_error < 0.5 and centre_error < 0.02, name
    assert has_only_colmap3_tables(database)


def test_a_database_keeps_its_schema_or_is_refused_naming_both(
    scene_matches, posed_scene, tmp_path
):
    features, matches = scene_matches
    db3, db4 = tmp_path / "db3.db", tmp_path / "db4.db"
    gift("import-colmap", features, matches, "--database", db3, "-q")
    gift("import-colmap", features, matches, "--database", db4, "--colmap-schema", 4, "-q")
    assert read_schema(db3).schema == 3 and read_schema(db4).schema == 4
    assert "rigs" in database_tables(db4) and "prior_qw" not in database_tables(db4)["images"]
    before = db3.read_bytes(), db4.read_bytes()

    result = gift("match", "--database", db4, "--colmap-schema", 3, ok=False)
    assert result.output == (
        f"Error: {db4}: the database is schema 4 (pycolmap 4.x tables; user_version 4020100 = "
        "COLMAP 4.2.1), not the schema 3 chosen (--colmap-schema 3); choose 4 to work on it\n"
    )
    result = gift("extract", posed_scene / "images", "--database", db3, "--colmap-schema", 4,
                  "--descriptor", "sift", ok=False)  # fmt: skip
    assert result.output.startswith(f"Error: {db3}: the database is schema 3 (COLMAP 3.x tables")
    assert "user_version 3800 = COLMAP 3.8), not the schema 4 chosen" in result.output
    assert (db3.read_bytes(), db4.read_bytes()) == before

    # A database neither gift nor COLMAP's SIFT filled: refused, naming what it is.
    foreign = tmp_path / "foreign.db"
    shutil.copy(db3, foreign)
    with contextlib.closing(sqlite3.connect(foreign)) as con, con:
        con.execute("DROP TABLE gift_attributes")
    result = gift("match", "--database", foreign, ok=False)
    assert result.output == (
        f"Error: {foreign}: no descriptors gift can match in this schema 3 (COLMAP 3.x tables; "
        "user_version 3800 = COLMAP 3.8) database: gift reads COLMAP's SIFT (uint8, 128 per "
        "keypoint) and what `gift extract --database` wrote\n"
    )
    assert has_only_colmap3_tables(foreign)  # pycolmap's upgrade undone, although it failed
    with pytest.raises(ColmapError, match="unknown schema 5"):
        resolve_schema(db3, 5)

    # Without a choice an existing database keeps its own; --overwrite starts a new one.
    assert resolve_schema(db4) == 4 and resolve_schema(db4, overwrite=True) == 3
    gift("import-colmap", features, matches, "--database", db4, "--overwrite", "-q")
    assert has_only_colmap3_tables(db4)


def test_rewrite_as_schema3_keeps_what_colmap_3_has(scene_matches, tmp_path):
    features, matches = scene_matches
    db3, db4 = tmp_path / "db3.db", tmp_path / "db4.db"
    import_colmap(features, matches, db4, schema=4)
    shutil.copy(db4, db3)
    rewrite_as_schema3(db3)
    assert has_only_colmap3_tables(db3) and read_schema(db3).schema == 3
    columns = {
        "cameras": "*",
        "images": "image_id, name, camera_id",
        "keypoints": "*",
        "matches": "*",
        "two_view_geometries": "pair_id, rows, cols, data, config, F, E, H, qvec, tvec",
        "gift_attributes": "*",
    }
    for table, picked in columns.items():  # the same ids and blobs
        assert table_rows(db3, table, picked) == table_rows(db4, table, picked), table
    # The conventions, as COLMAP 3.x reads the blobs: pair ids, uint32 matches, keypoints.
    (pair_id, rows, cols, data), *_ = table_rows(db3, "matches")
    image0, image1 = divmod(pair_id, 2147483647)
    assert (image0, image1, cols) == (1, 2, 2) and image0 < image1
    stored = np.frombuffer(data, np.uint32).reshape(rows, cols)
    (_, rows, cols, data, config, F), *_ = table_rows(
        db3, "two_view_geometries", "pair_id, rows, cols, data, config, F"
    )
    with pycolmap.Database.open(str(db4)) as db:
        np.testing.assert_array_equal(stored, db.read_matches(1, 2))
        geometry = db.read_two_view_geometry(1, 2)
        name = db.read_image(1).name
    inliers = np.frombuffer(data, np.uint32).reshape(rows, cols)
    np.testing.assert_array_equal(inliers, geometry.inlier_matches)
    assert config == geometry.config != 0  # set, not UNDEFINED
    np.testing.assert_array_equal(np.frombuffer(F).reshape(3, 3), geometry.F)  # row-major
    (_, rows, cols, data), *_ = table_rows(db3, "keypoints")
    keypoints = H5FeatureSource(features).read(name).keypoints
    np.testing.assert_allclose(np.frombuffer(data, np.float32).reshape(rows, cols), keypoints + 0.5)

    # A schema-3 database that pycolmap opened gets its tables back, with its pose priors.
    with contextlib.closing(sqlite3.connect(db3)) as con, con:
        con.execute("UPDATE images SET prior_qw = 1, prior_tx = 2.5 WHERE image_id = 2")
    untouched = db3.read_bytes()
    rewrite_as_schema3(db3)
    assert db3.read_bytes() == untouched  # nothing to do
    with schema_kept(db3) as schema:
        pycolmap.Database.open(str(db3)).close()
        assert schema == 3 and not has_only_colmap3_tables(db3)
    assert has_only_colmap3_tables(db3)
    assert table_rows(db3, "images", "image_id, prior_qw, prior_tx")[1] == (2, 1.0, 2.5)
    assert table_rows(db3, "gift_attributes") == table_rows(db4, "gift_attributes")
