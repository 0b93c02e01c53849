"""COLMAP databases (pycolmap 4.2.1): importing gift features and matches, and working
on a database directly (``gift extract --colmap-db``, ``gift match --colmap-db``).

A database is written in schema 3 (COLMAP 3.x's tables, the default for new ones) or 4
(pycolmap 4.x's); :mod:`giftcli.io.colmap.schema` says which one a database has and how a
schema-3 database keeps its tables although it is worked on with pycolmap 4.x.

What gets written, as COLMAP's own importer does it:

- a camera per image from its size (model ``SIMPLE_RADIAL`` unless told otherwise,
  focal length from the image's EXIF when there is one, else 1.2 x the longer side),
  one shared camera with ``single_camera``, or known intrinsics from a file;
- one rig per camera (the camera is its reference sensor) and one frame per image
  (schema 4 only: COLMAP 3.x has neither);
- keypoints shifted by +0.5: COLMAP puts the centre of the top-left pixel at
  (0.5, 0.5), gift (like hloc and OpenCV) at (0, 0);
- matches without the -1 entries, and two-view geometries verified by COLMAP's
  own geometric verification, so their configuration is set (pycolmap 4.2.1 skips
  UNDEFINED geometries in the mapper).

Descriptors (only by the database sink): SIFT as COLMAP's own uint8,
``clip(round(512 x), 0, 255)``, which COLMAP's matchers accept; learned float
descriptors as raw float32 bytes (type UNDEFINED in schema 4, which has a type
column), which gift reads back and COLMAP's matchers cannot use (match them with
``gift match --colmap-db``); the provenance says which descriptor is stored. The
provenance attributes of a gift features file are kept in an extra table
``gift_attributes`` that COLMAP ignores.

pycolmap is imported lazily: only these COLMAP paths need it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...features.extraction import ImageFeatures
from ...matching.match_pairs import (
    H5FeatureSource,
    MatchInputError,
    check_same_features,
    read_match_pairs,
    read_pair_matches,
    validate_match_input,
)
from ...matching.mutual_nn import matches0_to_pairs
from ...matching.pairs import Pair, dedup_pairs
from ...runtime.atomic import prepare_output, remove_stale_temporaries, temporary_path
from ..hdf5 import Features, OutputMismatchError, read_attrs, read_features
from .schema import (
    DEFAULT_SCHEMA,
    ColmapError,
    create_schema3,
    read_schema,
    remove_database,
    replace_database,
    resolve_schema,
    rewrite_as_schema3,
)

logger = logging.getLogger("giftcli")

ATTRS_TABLE = "gift_attributes"
DEFAULT_CAMERA_MODEL = "SIMPLE_RADIAL"
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
DEFAULT_FOCAL_FACTOR = 1.2
"""COLMAP's default focal length, in units of the longer image side, without EXIF."""
SIFT_BYTES = 128
"""Width of a COLMAP SIFT descriptor row (uint8)."""


# --- provenance table -----------------------------------------------------------------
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


def _write_db_attrs(database: Path, attrs: dict) -> None:
    with contextlib.closing(sqlite3.connect(database)) as con, con:
        con.execute(
            f"CREATE TABLE IF NOT EXISTS {ATTRS_TABLE} (key TEXT PRIMARY KEY NOT NULL, value TEXT)"
        )
        con.executemany(
            f"INSERT OR REPLACE INTO {ATTRS_TABLE} (key, value) VALUES (?, ?)",
            [(k, json.dumps(v)) for k, v in attrs.items() if v is not None],
        )


# --- cameras --------------------------------------------------------------------------


def camera_from_image_size(
    width: int, height: int, model: str = DEFAULT_CAMERA_MODEL, image_path: Path | None = None
):
    """A COLMAP camera for an image of ``width`` x ``height`` px, as COLMAP's importer
    makes it: the EXIF focal length of ``image_path`` when it has one (then marked as a
    prior), else ``1.2 * max(width, height)``; principal point at the image centre.
    """
    import pycolmap

    if model not in CAMERA_MODELS:
        raise ColmapError(f"unknown camera model {model!r}; choose from {list(CAMERA_MODELS)}")
    focal = None
    if image_path is not None and Path(image_path).is_file():
        bitmap = pycolmap.Bitmap.read(str(image_path), False)
        focal = bitmap.exif_focal_length() if bitmap is not None else None
    camera = pycolmap.Camera.create_from_model_name(
        1, model, focal or DEFAULT_FOCAL_FACTOR * max(width, height), int(width), int(height)
    )
    camera.has_prior_focal_length = focal is not None
    return camera


def read_intrinsics(path: Path) -> dict:
    """Known cameras from a text file in hloc's query-list format, by image name::

        <image name> <COLMAP model> <width> <height> <params...>

    ``#`` lines are comments. Each camera is marked as having a known focal length.

    Raises:
        ColmapError: a malformed line (file and line number in the message).
    """
    import pycolmap

    path = Path(path)
    cameras = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}:{number}"
        if len(fields) < 5:
            raise ColmapError(f"{where}: expected 'name MODEL WIDTH HEIGHT PARAMS...'")
        name, model = fields[0], fields[1]
        try:
            width, height = int(fields[2]), int(fields[3])
            params = [float(v) for v in fields[4:]]
        except ValueError as e:
            raise ColmapError(f"{where}: {e}") from e
        if model not in pycolmap.CameraModelId.__members__ or model == "INVALID":
            raise ColmapError(f"{where}: unknown camera model {model!r}")
        camera = pycolmap.Camera.create_from_model_name(1, model, 1.0, width, height)
        if len(params) != len(camera.params):
            raise ColmapError(
                f"{where}: {model} takes {len(camera.params)} parameters, got {len(params)}"
            )
        camera.params = params
        camera.has_prior_focal_length = True
        if name in cameras:
            raise ColmapError(f"{where}: image {name!r} listed twice")
        cameras[name] = camera
    return cameras


def _write_camera_and_rig(db, camera) -> tuple[int, int]:
    """Write a camera and the rig that has it as reference sensor -> (camera_id, rig_id)."""
    import pycolmap

    camera_id = db.write_camera(camera)
    camera.camera_id = camera_id
    rig = pycolmap.Rig()
    rig.add_ref_sensor(camera.sensor_id)
    return camera_id, db.write_rig(rig)


def _write_image_and_frame(db, name: str, camera_id: int, rig_id: int) -> int:
    """Write an image and its one-image frame of rig ``rig_id`` -> image_id."""
    import pycolmap

    image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
    frame = pycolmap.Frame()
    frame.rig_id = rig_id
    frame.add_data_id(db.read_image(image_id).data_id)
    db.write_frame(frame)
    return image_id


# --- keypoints and descriptors ----------------------------------------------------------


def to_colmap_keypoints(keypoints: np.ndarray) -> np.ndarray:
    """(N, 2) gift keypoints (pixel centre at 0) -> COLMAP's convention (centre at 0.5)."""
    return (np.asarray(keypoints, np.float32).reshape(-1, 2) + 0.5).astype(np.float32)


def encode_descriptors(descriptor: str, descriptors: np.ndarray):
    """(N, D) float descriptors -> ``pycolmap.FeatureDescriptors`` (see module doc)."""
    import pycolmap

    desc = np.asarray(descriptors, np.float32)
    if descriptor == "sift":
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
    if descriptor == "sift":
        if data.shape[1] != SIFT_BYTES:
            raise ColmapError(f"SIFT descriptors of {data.shape[1]} bytes, not {SIFT_BYTES}")
        desc = data.astype(np.float32) / 512.0
        return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    if data.shape[1] % 4:
        raise ColmapError(f"{descriptor} descriptors of {data.shape[1]} bytes, not float32 rows")
    return np.ascontiguousarray(data).view(np.float32).reshape(len(data), -1).copy()


# --- gift extract --colmap-db ---------------------------------------------------------------


class ColmapFeatureSink:
    """Features into a COLMAP database (the ``FeatureSink`` of ``gift extract``).

    Each image (camera, rig, frame, image, keypoints, descriptors) is written in one
    transaction, so a crash never leaves half an image and a rerun resumes. An image
    already in the database without features (e.g. from COLMAP's own import) keeps
    its camera. With ``overwrite``, a fresh database is built beside the old one and
    replaces it on :meth:`close` (:meth:`abort` deletes it and keeps the old one). A new
    database gets the tables of ``schema``; work on a schema-3 one inside
    :func:`giftcli.io.colmap.schema.schema_kept`.

    Raises:
        OutputMismatchError: the database holds features made with other settings.
    """

    def __init__(
        self,
        db_path: Path,
        image_dir: Path,
        attrs: dict,
        overwrite: bool = False,
        schema: int = DEFAULT_SCHEMA,
    ):
        import pycolmap

        self.path = Path(db_path)
        self.image_dir = Path(image_dir)
        self.attrs = dict(attrs)
        prepare_output(self.path)
        remove_stale_temporaries(self.path)  # those of killed --overwrite runs
        self.work = temporary_path(self.path) if overwrite else self.path
        if read_schema(self.work) is not None:
            self._check_resumable(read_db_attrs(self.work))
        elif schema == 3:
            create_schema3(self.work)
        _write_db_attrs(self.work, self.attrs)  # before pycolmap opens it (see above)
        self.db = pycolmap.Database.open(str(self.work))
        self.written = 0  # images written by this run

    def _check_resumable(self, existing: dict) -> None:
        if not existing:
            with open_database(self.work) as db:
                if db.num_keypoints():
                    raise OutputMismatchError(
                        f"{self.path} holds keypoints that gift did not write; "
                        "pass --overwrite or choose another database"
                    )
        for key, value in self.attrs.items():
            if key != "gift_version" and key in existing and existing[key] != value:
                raise OutputMismatchError(
                    f"{self.path} was made with {key}={existing[key]!r}, not {value!r}; "
                    "pass --overwrite or choose another database"
                )

    def done_names(self) -> set[str]:
        return {
            image.name
            for image in self.db.read_all_images()
            if self.db.exists_keypoints(image.image_id)
        }

    def put(self, name: str, features: ImageFeatures) -> None:
        import pycolmap

        with pycolmap.DatabaseTransaction(self.db):
            image = self.db.read_image_with_name(name)
            if image is not None and self.db.exists_keypoints(image.image_id):
                return  # done before (a resumed run that also writes another sink)
            if image is None:
                w, h = features.image_size
                camera = camera_from_image_size(w, h, image_path=self.image_dir / name)
                image_id = _write_image_and_frame(
                    self.db, name, *_write_camera_and_rig(self.db, camera)
                )
            else:
                image_id = image.image_id
            self.db.write_keypoints(image_id, to_colmap_keypoints(features.keypoints.xy))
            self.db.write_descriptors(
                image_id, encode_descriptors(self.attrs["descriptor"], features.descriptors)
            )
        self.written += 1

    def close(self) -> None:
        self.db.close()
        if self.work != self.path:
            replace_database(self.work, self.path)

    def abort(self) -> None:
        self.db.close()
        if self.work != self.path:
            remove_database(self.work)
            logger.warning("%s: left as it was (--overwrite did not finish)", self.path)
        elif self.written:
            logger.warning("%s: %d more image(s) saved; a rerun resumes", self.path, self.written)


# --- gift match --colmap-db ---------------------------------------------------------------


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


class ColmapFeatureSource:
    """Features read back from a database written by ``gift extract --colmap-db``, or
    one holding COLMAP's own SIFT (``colmap feature_extractor``, 3.x or 4.x). Work on a
    schema-3 database inside :func:`giftcli.io.colmap.schema.schema_kept`.

    Raises:
        ColmapError: missing database, or one without descriptors gift can read (the
            message names its schema and COLMAP version).
    """

    def __init__(self, database: Path) -> None:
        import pycolmap

        self.path = Path(database)
        if not self.path.is_file():
            raise ColmapError(f"{self.path}: no such database")
        found = read_schema(self.path)  # before pycolmap opens (and upgrades) it
        self.attrs = read_db_attrs(self.path)  # before pycolmap opens it (see above)
        self.db = open_database(self.path)
        self._images = {
            image.name: image
            for image in self.db.read_all_images()
            if self.db.exists_keypoints(image.image_id)
        }
        if not self.attrs:
            first = next(iter(self._images.values()), None)
            stored = None
            if first is not None and self.db.exists_descriptors(first.image_id):
                stored = self.db.read_descriptors(first.image_id)
            if (
                stored is None
                or stored.type != pycolmap.FeatureExtractorType.SIFT
                or np.asarray(stored.data).shape[1] != SIFT_BYTES
            ):
                self.db.close()
                raise ColmapError(
                    f"{self.path}: no descriptors gift can match in this "
                    f"{found or 'empty'} database: gift reads COLMAP's SIFT "
                    f"(uint8, {SIFT_BYTES} per keypoint) and what `gift extract --colmap-db` wrote"
                )
            self.attrs = {"descriptor": "sift", "descriptor_dim": SIFT_BYTES}

    def names(self) -> list[str]:
        return sorted(self._images)

    def shapes(self) -> dict[str, tuple[int, int]]:
        out = {}
        for name, image in self._images.items():
            count = self.db.num_keypoints_for_image(image.image_id)
            dim = self.read(name).descriptors.shape[1] if count else 0
            out[name] = (count, dim)
        return out

    def read(self, name: str) -> Features:
        image = self._images[name]
        keypoints = np.asarray(self.db.read_keypoints(image.image_id), np.float32)[:, :2] - 0.5
        if not self.db.exists_descriptors(image.image_id):
            raise ColmapError(f"{self.path}: image {name!r} has keypoints but no descriptors")
        try:
            descriptors = decode_descriptors(
                self.attrs["descriptor"], self.db.read_descriptors(image.image_id)
            )
        except ColmapError as e:
            raise ColmapError(f"{self.path}: image {name!r}: {e}") from e
        if len(descriptors) != len(keypoints):
            raise ColmapError(
                f"{self.path}: image {name!r} has {len(keypoints)} keypoints "
                f"but {len(descriptors)} descriptors"
            )
        camera = self.db.read_camera(image.camera_id)
        return Features(
            keypoints.astype(np.float32),
            descriptors,
            np.ones(len(keypoints), np.float32),
            np.array([camera.width, camera.height], np.int64),
        )

    def close(self) -> None:
        self.db.close()


@dataclass(frozen=True)
class VerificationOptions:
    """COLMAP geometric verification: RANSAC error in px, minimum inliers, threads, and
    the RANSAC seed (fixed, so that the same input gives the same database)."""

    max_error_px: float = 4.0
    min_num_inliers: int = 15
    num_threads: int = -1
    random_seed: int = 0


def verify_database(database: Path, options: VerificationOptions = VerificationOptions()) -> None:
    """Run COLMAP's geometric verification on every matched pair not yet verified.

    The resulting two-view geometries have their configuration set (CALIBRATED when
    both cameras have a known focal length, else UNCALIBRATED, PLANAR, ...). The
    matches must be valid: call this only on databases written through this module.
    """
    import pycolmap

    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.min_num_inliers = options.min_num_inliers
    two_view.ransac.max_error = options.max_error_px
    two_view.ransac.min_inlier_ratio = 0.1  # hloc's values for learned features
    two_view.ransac.max_num_trials = 20000
    two_view.ransac.random_seed = options.random_seed
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = options.num_threads
    pycolmap.geometric_verification(
        str(database), verifier, pycolmap.ExistingMatchedPairingOptions(), two_view
    )


class ColmapMatchSink:
    """Matches into a database whose images hold the matched keypoints; verified on close.

    Args:
        database: an existing database (e.g. from ``gift extract --colmap-db``).
        keypoint_counts: ``{name: number of keypoints}`` of every image to be matched,
            from the feature source; each must be in the database with that many.

    Work on a schema-3 database inside :func:`giftcli.io.colmap.schema.schema_kept`.

    Raises:
        MatchInputError: images missing from the database or with other keypoints.
    """

    def __init__(
        self,
        database: Path,
        keypoint_counts: dict[str, int],
        verification: VerificationOptions = VerificationOptions(),
    ) -> None:
        self.path = Path(database)
        self.verification = verification
        self.db = open_database(self.path)
        try:
            self.ids = self._check_keypoints(keypoint_counts)
        except MatchInputError:
            self.db.close()
            raise
        self.written = 0  # pairs written by this run

    def _check_keypoints(self, keypoint_counts: dict[str, int]) -> dict[str, int]:
        images = {image.name: image.image_id for image in self.db.read_all_images()}
        missing = sorted(n for n in keypoint_counts if n not in images)
        if missing:
            raise MatchInputError(
                f"{self.path}: {len(missing)} matched image(s) not in the database: "
                + ", ".join(missing[:10])
            )
        differ = [
            f"{n} ({self.db.num_keypoints_for_image(images[n])} vs {c})"
            for n, c in sorted(keypoint_counts.items())
            if self.db.num_keypoints_for_image(images[n]) != c
        ]
        if differ:
            raise MatchInputError(
                f"{self.path}: keypoints differ from the features being matched: "
                + ", ".join(differ[:10])
            )
        return images

    def is_done(self, name0: str, name1: str) -> bool:
        return self.db.exists_matches(self.ids[name0], self.ids[name1])

    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
        # -1 must go first: pycolmap would store it as 4294967295.
        pairs = matches0_to_pairs(matches0).astype(np.uint32)
        self.db.write_matches(self.ids[name0], self.ids[name1], pairs)
        self.written += 1

    def close(self) -> None:
        self.db.close()
        verify_database(self.path, self.verification)

    def abort(self) -> None:
        self.db.close()
        if self.written:
            logger.warning(
                "%s: %d more pair(s) matched and saved, not yet verified; a rerun matches "
                "the rest and verifies them all",
                self.path,
                self.written,
            )


# --- gift import-colmap ---------------------------------------------------------------


@dataclass
class ImportReport:
    """What an import wrote."""

    num_images: int
    num_pairs: int
    num_matches: int
    num_verified_pairs: int
    num_inlier_matches: int


def _cameras_for(
    features: Path,
    sizes: dict[str, tuple[int, int]],
    image_dir: Path | None,
    camera_model: str,
    single_camera: bool,
    intrinsics: Path | None,
) -> dict:
    """``{name: camera}``; images sharing one camera object share one database camera."""
    known = read_intrinsics(intrinsics) if intrinsics is not None else {}
    unknown = sorted(set(known) - set(sizes))
    if unknown:
        raise ColmapError(f"{intrinsics}: images not in {features}: {', '.join(unknown[:10])}")
    for name, camera in known.items():
        if (camera.width, camera.height) != sizes[name]:
            raise ColmapError(
                f"{intrinsics}: {name} is {camera.width}x{camera.height} there, "
                f"but {sizes[name][0]}x{sizes[name][1]} in {features}"
            )
    if single_camera:
        distinct = sorted({f"{w}x{h}" for w, h in sizes.values()})
        if len(distinct) > 1:
            raise ColmapError(
                f"{features}: --single-camera needs one image size, found {', '.join(distinct)}"
            )
        listed = {(c.model_name, tuple(c.params)) for c in known.values()}
        if len(listed) > 1:
            raise ColmapError(f"{intrinsics}: --single-camera, but it lists different cameras")
        first = next(iter(sorted(sizes)))
        camera = next(iter(known.values()), None) or camera_from_image_size(
            *sizes[first], camera_model, image_dir / first if image_dir else None
        )
        return dict.fromkeys(sizes, camera)
    return {
        name: known.get(name)
        or camera_from_image_size(w, h, camera_model, image_dir / name if image_dir else None)
        for name, (w, h) in sizes.items()
    }


def import_colmap(
    features: Path,
    matches: Path,
    database: Path,
    image_dir: Path | None = None,
    camera_model: str = DEFAULT_CAMERA_MODEL,
    single_camera: bool = False,
    intrinsics: Path | None = None,
    pairs: list[Pair] | None = None,
    verification: VerificationOptions = VerificationOptions(),
    overwrite: bool = False,
    schema: int = DEFAULT_SCHEMA,
    pairs_where: str = "the pairs",
) -> ImportReport:
    """Write features and matches into a new COLMAP database, then verify the pairs.

    Everything is checked first; the database is built under a temporary name and
    renamed when complete, so a failure leaves no (or the old) database behind.

    Args:
        features, matches: hloc-layout files written by ``gift extract`` / ``gift match``.
        database: the database to create.
        image_dir: the images, for EXIF focal lengths (optional).
        camera_model: COLMAP model of the cameras made from image sizes.
        single_camera: one camera for all images (they must share one size).
        intrinsics: known cameras (:func:`read_intrinsics`); they override the others.
        pairs: the pairs to import (default: every pair in ``matches``).
        overwrite: replace an existing database.
        schema: 3 (COLMAP 3.x's tables) or 4 (pycolmap 4.x's); see :mod:`giftcli.io.colmap.schema`.
        pairs_where: where ``pairs`` come from (e.g. the pairs file), for messages.

    Raises:
        ColmapError, MatchInputError: bad or inconsistent input (nothing written).
    """
    import pycolmap

    database = Path(database)
    schema = resolve_schema(database, schema, overwrite=True)  # a new database: checks the choice
    prepare_output(database)
    if database.exists() and not overwrite:
        raise ColmapError(f"{database}: already exists; pass --overwrite to replace it")
    source = H5FeatureSource(features)
    names = source.names()
    where = str(matches) if pairs is None else pairs_where
    pairs = dedup_pairs(read_match_pairs(matches, names) if pairs is None else pairs)
    check_same_features(read_attrs(matches), source.attrs, matches)
    shapes = validate_match_input(source, pairs, where)
    pair_matches = {
        pair: read_pair_matches(matches, *pair, (shapes[pair[0]][0], shapes[pair[1]][0]))[0]
        for pair in pairs
    }
    keypoints, sizes = {}, {}
    for name in names:
        feats = read_features(features, name)
        keypoints[name] = to_colmap_keypoints(feats.keypoints)
        sizes[name] = (int(feats.image_size[0]), int(feats.image_size[1]))
    cameras = _cameras_for(features, sizes, image_dir, camera_model, single_camera, intrinsics)

    tmp = temporary_path(database)
    remove_stale_temporaries(database)  # those of killed runs, and a failed one of ours
    try:
        with pycolmap.Database.open(str(tmp)) as db, pycolmap.DatabaseTransaction(db):
            written: dict[int, tuple[int, int]] = {}
            ids = {}
            for name in names:
                camera = cameras[name]
                if id(camera) not in written:
                    written[id(camera)] = _write_camera_and_rig(db, camera)
                ids[name] = _write_image_and_frame(db, name, *written[id(camera)])
                db.write_keypoints(ids[name], keypoints[name])
            for (n0, n1), idx in pair_matches.items():
                if len(idx):
                    db.write_matches(ids[n0], ids[n1], idx.astype(np.uint32))
        _write_db_attrs(tmp, source.attrs)
        verify_database(tmp, verification)
        with pycolmap.Database.open(str(tmp)) as db:
            report = ImportReport(
                num_images=db.num_images(),
                num_pairs=db.num_matched_image_pairs(),
                num_matches=db.num_matches(),
                num_verified_pairs=db.num_verified_image_pairs(),
                num_inlier_matches=db.num_inlier_matches(),
            )
        if schema == 3:
            rewrite_as_schema3(tmp)
        replace_database(tmp, database)
    finally:
        remove_database(tmp)
    return report
