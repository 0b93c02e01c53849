"""The data that crosses module boundaries: keypoints, one image's features, image pairs,
and the protocols of detectors, descriptors, feature sources and sinks.

Coordinates are gift's everywhere: the centre of the top-left pixel is (0, 0) (hloc's
and OpenCV's convention; COLMAP's adds 0.5, see :mod:`giftcli.io.colmap.database`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

UNIT_NORM_TOLERANCE = 0.01
"""How far a stored descriptor's L2 norm may be from 1 (bf16 rounding)."""

Pair = tuple[str, str]
"""Two image names; pairs are unordered (a file never holds (a, b) and (b, a))."""


@dataclass
class Keypoints:
    """Detected keypoints in pixel-centre coordinates (top-left pixel centre = (0, 0)).

    ``sizes``/``angles``/``octaves`` follow OpenCV's ``KeyPoint`` (diameter in px,
    degrees, packed octave) so that SIFT can describe DoG keypoints as it found them.
    ``measured`` says whether sizes and angles were measured in the image (DoG) or
    are placeholders (the grid detector, :meth:`from_xy`): only measured ones place
    GIFT's ``detector`` group windows.
    """

    xy: np.ndarray  # (N, 2) float32
    scores: np.ndarray  # (N,) float32
    sizes: np.ndarray  # (N,) float32
    angles: np.ndarray  # (N,) float32, -1 = no orientation
    octaves: np.ndarray  # (N,) int32
    measured: bool = True

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, index: np.ndarray) -> Keypoints:
        return Keypoints(*(a[index] for a in self.arrays()), measured=self.measured)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.xy, self.scores, self.sizes, self.angles, self.octaves

    @classmethod
    def empty(cls) -> Keypoints:
        return cls.from_xy(np.zeros((0, 2), np.float32))

    @classmethod
    def from_xy(cls, xy: np.ndarray, size: float = 16.0) -> Keypoints:
        """Keypoints at given (N, 2) positions, upright, of one placeholder ``size``."""
        xy = np.asarray(xy, np.float32).reshape(-1, 2)
        n = len(xy)
        return cls(
            xy,
            np.ones(n, np.float32),
            np.full(n, size, np.float32),
            np.zeros(n, np.float32),
            np.zeros(n, np.int32),
            measured=False,
        )

    @classmethod
    def from_cv(cls, kps: list) -> Keypoints:
        if not kps:
            return cls.empty()
        return cls(
            np.array([k.pt for k in kps], np.float32).reshape(-1, 2),
            np.array([k.response for k in kps], np.float32),
            np.array([k.size for k in kps], np.float32),
            np.array([k.angle for k in kps], np.float32),
            np.array([k.octave for k in kps], np.int32),
        )

    def to_cv(self) -> list:
        return [
            cv2.KeyPoint(float(x), float(y), float(s), float(a), float(r), int(o))
            for (x, y), r, s, a, o in zip(*self.arrays(), strict=True)
        ]


@dataclass
class Features:
    """One image's features, as extracted, stored in a features file or a COLMAP
    database, and read back (descriptors in the API orientation, (N, D))."""

    keypoints: np.ndarray  # (N, 2) float32, original-image pixels
    descriptors: np.ndarray  # (N, D) float32, L2-normalised
    scores: np.ndarray  # (N,) float32
    image_size: tuple[int, int]  # (W, H) of the original image

    def problem(self, unit_norm: bool = False) -> str | None:
        """What is wrong with these arrays as one image's features, or None: shapes that
        disagree, values that are not finite, keypoints outside the image (1 px of
        slack), and with ``unit_norm`` descriptor rows whose L2 norm is neither 1 nor 0
        (within :data:`UNIT_NORM_TOLERANCE`)."""
        kp, desc, scores = self.keypoints, self.descriptors, self.scores
        w, h = self.image_size
        if not (w > 0 and h > 0):
            return f"image size {w}x{h} is not positive"
        if kp.ndim != 2 or kp.shape[1] != 2:
            return f"keypoints have shape {kp.shape}, expected (N, 2)"
        n = len(kp)
        if desc.ndim != 2 or (len(desc) != n and n):
            return f"descriptors have shape {desc.shape}, expected ({n}, D) for {n} keypoints"
        if scores.shape != (n,):
            return f"scores have shape {scores.shape}, expected ({n},)"
        for what, values in (("keypoints", kp), ("descriptors", desc), ("scores", scores)):
            if not np.isfinite(values).all():
                bad = int((~np.isfinite(values)).sum())
                return f"{what} hold {bad} value(s) that are NaN or infinite"
        if n and not ((kp.min(0) >= -1).all() and kp[:, 0].max() <= w and kp[:, 1].max() <= h):
            return f"keypoints lie outside the {w}x{h} image"
        if unit_norm and n and desc.shape[1]:
            norms = np.linalg.norm(desc.astype(np.float64), axis=1)
            odd = (np.abs(norms - 1) > UNIT_NORM_TOLERANCE) & (norms > 0)
            if odd.any():
                return f"{int(odd.sum())} descriptor(s) are not unit length (gift writes unit rows)"
        return None


class Detector(Protocol):
    """Finds keypoints in an (H, W, 3) uint8 RGB image (:mod:`giftcli.features.detectors`)."""

    name: str

    def config(self) -> dict: ...
    def detect(self, image: np.ndarray) -> Keypoints: ...


class Descriptor(Protocol):
    """Describes keypoints of an (H, W, 3) uint8 RGB image -> (N, D) float32 unit rows
    (:mod:`giftcli.features.descriptors`)."""

    name: str

    def describe(self, image: np.ndarray, keypoints: Keypoints) -> np.ndarray: ...


class FeatureSource(Protocol):
    """Where features are read from: a features file or a COLMAP database."""

    path: Path
    attrs: dict
    bad: dict[str, str]  # image: why it is unusable (found by :meth:`shapes`)

    def names(self) -> list[str]: ...
    def shapes(self) -> dict[str, tuple[int, int]]: ...
    def digests(self, names: list[str]) -> dict[str, str]: ...
    def read(self, name: str) -> Features: ...


class FeatureSink(Protocol):
    """Where extracted features go: a features file or a COLMAP database.

    A run ends with :meth:`close` when it is complete, or :meth:`abort` after an error
    or an interrupt (which keeps what is finished and never replaces an older output
    with a partial one).
    """

    def done_names(self) -> set[str]: ...
    def put(self, name: str, features: Features) -> None: ...
    def put_file(self, source: Path, names: list[str]) -> None:
        """Put the images ``names``, all that the features file ``source`` holds (a
        cluster's finished shard), as a whole; an image the sink holds already ends
        with the same features as before."""

    def close(self) -> None: ...
    def abort(self) -> None: ...


class MatchSink(Protocol):
    """Where matches go; :meth:`close` ends a complete run, :meth:`abort` one stopped by
    an error or an interrupt (keeping what is finished, doing no more work)."""

    def stored_order(self, name0: str, name1: str) -> Pair: ...
    def is_done(self, name0: str, name1: str) -> bool: ...
    def put(self, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None: ...
    def put_file(self, source: Path, pairs: list[Pair]) -> None:
        """Put the ``pairs``, all that the matches file ``source`` holds (a cluster's
        finished shard, keyed ``names_to_pair(name0, name1)``), as a whole; a pair the
        sink holds already ends with the same matches as before."""

    def close(self) -> None: ...
    def abort(self) -> None: ...
