"""COLMAP databases as outputs of ``gift extract --database`` (features) and
``gift match --database`` (matches, then verified two-view geometries)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ...runtime.atomic import prepare_output, remove_stale_temporaries, temporary_path
from ...types import Features, Pair
from ..features_file import iter_features
from ..matches_file import MatchInputError, iter_matches0, matches0_to_pairs
from ..staged_h5 import OutputMismatchError
from .cameras import CameraOptions, camera_from_image_size, known_camera, read_intrinsics
from .database import (
    encode_descriptors,
    open_database,
    read_db_attrs,
    to_colmap_keypoints,
    write_camera_and_rig,
    write_db_attrs,
    write_image_and_frame,
)
from .schema import (
    DEFAULT_SCHEMA,
    ColmapError,
    create_schema3,
    read_schema,
    remove_database,
    replace_database,
)
from .verification import VerificationOptions, verify_database

logger = logging.getLogger("giftcli")


class ColmapFeatureSink:
    """Features into a COLMAP database (the ``FeatureSink`` of ``gift extract``).

    Each image (camera, rig, frame, image, keypoints, descriptors) is written in one
    transaction, so a crash never leaves half an image and a rerun resumes. A new
    image's camera is made as ``cameras`` says; an image already in the database without
    features (e.g. from COLMAP's own import) keeps its camera. With ``overwrite``, a
    fresh database is built beside the old one and replaces it on :meth:`close`
    (:meth:`abort` deletes it and keeps the old one). A new database gets the tables of
    ``schema``; work on a schema-3 one inside :func:`giftcli.io.colmap.schema.schema_kept`.

    Raises:
        OutputMismatchError: the database holds features made with other settings.
        ColmapError: an unreadable intrinsics file; later, from :meth:`put`, an image
            whose size differs from its known camera or from the single camera's.
    """

    def __init__(
        self,
        db_path: Path,
        image_dir: Path,
        attrs: dict,
        overwrite: bool = False,
        schema: int = DEFAULT_SCHEMA,
        cameras: CameraOptions = CameraOptions(),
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
        write_db_attrs(self.work, self.attrs)  # before pycolmap opens it (see above)
        self.cameras = cameras
        self.known = read_intrinsics(cameras.intrinsics) if cameras.intrinsics else {}
        self.db = pycolmap.Database.open(str(self.work))
        self.shared = self._shared_camera() if cameras.single else None
        self.written = 0  # images written by this run

    def _shared_camera(self) -> tuple[int, int, tuple[int, int]] | None:
        """The single camera a resumed ``--single-camera`` run goes on with:
        (camera_id, rig_id, size), or None before the first image."""
        images = self.db.read_all_images()
        if not images:
            return None
        camera = self.db.read_camera(images[0].camera_id)
        rig = self.db.read_rig_with_sensor(camera.sensor_id)
        return camera.camera_id, rig.rig_id, (camera.width, camera.height)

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

    def put(self, name: str, features: Features) -> None:
        import pycolmap

        with pycolmap.DatabaseTransaction(self.db):
            self.written += self._write(name, features)

    def put_file(self, source: Path, names: list[str]) -> None:
        """Put the images ``names`` of the features file ``source`` (a finished shard)
        in one transaction."""
        import pycolmap

        with pycolmap.DatabaseTransaction(self.db):
            written = sum(
                self._write(name, features) for name, features in iter_features(source, names)
            )
        self.written += written

    def _write(self, name: str, features: Features) -> int:
        """Write one image's rows (inside a transaction); 0 if it has them already."""
        image = self.db.read_image_with_name(name)
        if image is not None and self.db.exists_keypoints(image.image_id):
            return 0  # done before (a resumed run that also writes another sink)
        if image is None:
            camera_id, rig_id = self._camera_for(name, *features.image_size)
            image_id = write_image_and_frame(self.db, name, camera_id, rig_id)
        else:
            image_id = image.image_id
        self.db.write_keypoints(image_id, to_colmap_keypoints(features.keypoints))
        self.db.write_descriptors(
            image_id, encode_descriptors(self.attrs["descriptor"], features.descriptors)
        )
        return 1

    def _camera_for(self, name: str, width: int, height: int) -> tuple[int, int]:
        """(camera_id, rig_id) for a new image: the single camera, or a new one."""
        size = (int(width), int(height))
        if self.shared is not None:
            camera_id, rig_id, shared_size = self.shared
            if size != shared_size:
                raise ColmapError(
                    f"{self.path}: --single-camera needs one image size; {name} is "
                    f"{size[0]}x{size[1]}, the camera {shared_size[0]}x{shared_size[1]}"
                )
            return camera_id, rig_id
        seen = f"the image is {size[0]}x{size[1]}"
        camera = known_camera(self.known, name, size, self.cameras.intrinsics, seen)
        if camera is None:
            camera = camera_from_image_size(*size, self.cameras.model, self.image_dir / name)
        ids = write_camera_and_rig(self.db, camera)
        if self.cameras.single:
            self.shared = (*ids, size)
        return ids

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


class ColmapMatchSink:
    """Matches into a database whose images hold the matched keypoints; verified on close.

    Args:
        database: an existing database (e.g. from ``gift extract --database``).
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

    def stored_order(self, name0: str, name1: str) -> Pair:
        return name0, name1  # a database's pairs have no order

    def is_done(self, name0: str, name1: str) -> bool:
        return self.db.exists_matches(self.ids[name0], self.ids[name1])

    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
        # -1 must go first: pycolmap would store it as 4294967295.
        pairs = matches0_to_pairs(matches0).astype(np.uint32)
        self.db.write_matches(self.ids[name0], self.ids[name1], pairs)
        self.written += 1

    def put_file(self, source: Path, pairs: list[Pair]) -> None:
        """Put the ``pairs`` of the matches file ``source`` (a finished shard) that the
        database lacks, in one transaction."""
        import pycolmap

        todo = [pair for pair in pairs if not self.is_done(*pair)]
        with pycolmap.DatabaseTransaction(self.db):
            for (name0, name1), matches0, scores0 in iter_matches0(source, todo):
                self.put(name0, name1, matches0, scores0)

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
