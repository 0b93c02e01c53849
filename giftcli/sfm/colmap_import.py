"""``gift import-colmap``: features and matches files into a new COLMAP database, with
two-view geometries verified by COLMAP (so that the mapper uses them).

What gets written, as COLMAP's own importer does it: a camera per image
(:mod:`giftcli.io.colmap.cameras`), the images with their keypoints, the matches
without the -1 entries, and the verified geometries, whose configuration is set
(pycolmap 4.2.1 skips UNDEFINED geometries in the mapper).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.colmap.cameras import CameraOptions, cameras_for
from ..io.colmap.database import (
    to_colmap_keypoints,
    write_camera_and_rig,
    write_db_attrs,
    write_image_and_frame,
)
from ..io.colmap.schema import (
    DEFAULT_SCHEMA,
    ColmapError,
    remove_database,
    replace_database,
    resolve_schema,
    rewrite_as_schema3,
)
from ..io.colmap.verification import VerificationOptions, verify_database
from ..io.features_file import FeaturesError, H5FeatureSource, iter_features
from ..io.h5_reading import read_attrs
from ..io.match_input import check_same_features, validate_match_input
from ..io.matches_file import read_match_pairs, read_pair_matches
from ..matching.pairs import dedup_pairs, read_pairs
from ..runtime.atomic import prepare_output, remove_stale_temporaries, temporary_path
from ..runtime.errors import listing


@dataclass
class ImportReport:
    """What an import wrote."""

    database: Path
    num_images: int
    num_pairs: int
    num_matches: int
    num_verified_pairs: int
    num_inlier_matches: int


def import_colmap(
    features: Path,
    matches: Path,
    database: Path,
    image_dir: Path | None = None,
    *,
    cameras: CameraOptions = CameraOptions(),
    pairs: Path | None = None,
    verification: VerificationOptions = VerificationOptions(),
    overwrite: bool = False,
    schema: int | None = None,
) -> ImportReport:
    """Write features and matches into a new COLMAP database, then verify the pairs;
    returns what was written, with the ``database``.

    Everything is checked first; the database is built under a temporary name and
    renamed when complete, so a failure leaves no (or the old) database behind.

    Args:
        features, matches: hloc-layout files written by ``gift extract`` / ``gift match``.
        database: the database to create.
        image_dir: the images, for EXIF focal lengths (optional).
        cameras: how the cameras are made: their model, one for all images (they must
            share one size), known ones that override the others.
        pairs: a pairs file: import those pairs (default: every pair in ``matches``).
        overwrite: replace an existing database.
        schema: 3 (COLMAP 3.x's tables, the default) or 4 (pycolmap 4.x's); see
            :mod:`giftcli.io.colmap.schema`.

    Raises:
        ColmapError, MatchInputError: bad or inconsistent input (nothing written).
    """
    import pycolmap

    database = Path(database)
    schema = resolve_schema(database, schema or DEFAULT_SCHEMA, overwrite=True)  # a new one
    prepare_output(database)
    if database.exists() and not overwrite:
        raise ColmapError(f"{database}: already exists; pass --overwrite to replace it")
    source = H5FeatureSource(features)
    names = source.names()
    where = str(matches if pairs is None else pairs)
    pair_list = dedup_pairs(
        read_match_pairs(matches, names) if pairs is None else read_pairs(pairs)
    )
    check_same_features(read_attrs(matches), source.attrs, matches)
    validate_match_input(source, pair_list, where)
    if source.bad:  # every image is imported: one that is unusable refuses the import
        raise FeaturesError(listing(sorted(source.bad.values()), 3))
    points, sizes = {}, {}  # the descriptors are not kept: they are not imported
    for name, feats in iter_features(features, names):
        points[name], sizes[name] = feats.keypoints, feats.image_size
    pair_matches = {
        pair: read_pair_matches(matches, *pair, (points[pair[0]], points[pair[1]]))[0]
        for pair in pair_list
    }
    keypoints = {name: to_colmap_keypoints(xy) for name, xy in points.items()}
    image_cameras = cameras_for(features, sizes, image_dir, cameras)

    tmp = temporary_path(database)
    remove_stale_temporaries(database)  # those of killed runs, and a failed one of ours
    try:
        with pycolmap.Database.open(str(tmp)) as db, pycolmap.DatabaseTransaction(db):
            written: dict[int, tuple[int, int]] = {}
            ids = {}
            for name in names:
                camera = image_cameras[name]
                if id(camera) not in written:
                    written[id(camera)] = write_camera_and_rig(db, camera)
                ids[name] = write_image_and_frame(db, name, *written[id(camera)])
                db.write_keypoints(ids[name], keypoints[name])
            for (n0, n1), idx in pair_matches.items():
                if len(idx):
                    db.write_matches(ids[n0], ids[n1], idx.astype(np.uint32))
        write_db_attrs(tmp, source.attrs)
        verify_database(tmp, verification)
        with pycolmap.Database.open(str(tmp)) as db:
            report = ImportReport(
                database=database,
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
