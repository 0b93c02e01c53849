"""Features read back from a COLMAP database: what ``gift extract --database`` wrote, or
COLMAP's own SIFT (the feature source of ``gift match --database``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...types import Features
from ..features_file import FeaturesError, keypoints_digest
from .database import SIFT, SIFT_BYTES, decode_descriptors, open_database, read_db_attrs
from .schema import ColmapError, read_schema


class ColmapFeatureSource:
    """Features read back from a database written by ``gift extract --database``, or
    one holding COLMAP's own SIFT (``colmap feature_extractor``, 3.x or 4.x). Work on a
    schema-3 database inside :func:`giftcli.io.colmap.schema.schema_kept`.

    Raises:
        ColmapError: missing database, or one without descriptors gift can read (the
            message names its schema and COLMAP version).
    """

    def __init__(self, database: Path) -> None:
        import pycolmap

        self.path = Path(database)
        self.bad: dict[str, str] = {}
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
                    f"(uint8, {SIFT_BYTES} per keypoint) and what `gift extract --database` wrote"
                )
            self.attrs = {"descriptor": SIFT, "descriptor_dim": SIFT_BYTES}

    def names(self) -> list[str]:
        return sorted(self._images)

    def shapes(self) -> dict[str, tuple[int, int]]:
        out = {}
        for name, image in self._images.items():
            count = self.db.num_keypoints_for_image(image.image_id)
            dim = self.read(name).descriptors.shape[1] if count else 0
            out[name] = (count, dim)
        return out

    def digests(self, names: list[str]) -> dict[str, str]:
        return {n: keypoints_digest(self._keypoints(n)) for n in names}

    def _keypoints(self, name: str) -> np.ndarray:
        image = self._images[name]
        return np.asarray(self.db.read_keypoints(image.image_id), np.float32)[:, :2] - 0.5

    def read(self, name: str) -> Features:
        """One image's features, checked (:meth:`giftcli.types.Features.problem`).

        Raises:
            ColmapError: keypoints without descriptors, or counts that differ.
            FeaturesError: values that are not finite, keypoints outside the image.
        """
        image = self._images[name]
        keypoints = self._keypoints(name)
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
        features = Features(
            keypoints.astype(np.float32),
            descriptors,
            np.ones(len(keypoints), np.float32),
            (int(camera.width), int(camera.height)),
        )
        problem = features.problem()
        if problem:
            raise FeaturesError(f"{self.path}: image {name}: {problem}")
        return features

    def close(self) -> None:
        self.db.close()
