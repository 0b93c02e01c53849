"""Keypoint detectors: DoG (OpenCV SIFT's detector) and a regular grid."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..io.images import to_gray


@dataclass
class Keypoints:
    """Detected keypoints in pixel-centre coordinates (top-left pixel centre = (0, 0)).

    ``sizes``/``angles``/``octaves`` follow OpenCV's ``KeyPoint`` (diameter in px,
    degrees, packed octave) so that SIFT can describe DoG keypoints as it found them.
    ``measured`` says whether sizes and angles were measured in the image (DoG) or
    are placeholders (the grid detector): only measured ones place GIFT's
    ``detector`` group windows.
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
        return cls(
            np.zeros((0, 2), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.int32),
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


class DoGDetector:
    """Difference-of-Gaussians keypoints from OpenCV's SIFT, sub-pixel accurate.

    ``enable_precise_upscale`` removes OpenCV's quarter-pixel bias from the
    upsampled first octave. The ``max_keypoints`` strongest responses are kept.
    """

    name = "dog"

    def __init__(self, max_keypoints: int = 4096, contrast_threshold: float = 0.01) -> None:
        self.max_keypoints = max_keypoints
        self.sift = cv2.SIFT_create(
            contrastThreshold=contrast_threshold, enable_precise_upscale=True
        )

    def config(self) -> dict:
        return {"name": self.name, "max_keypoints": self.max_keypoints}

    def detect(self, image: np.ndarray) -> Keypoints:
        """(H, W, 3) uint8 RGB -> keypoints, strongest first."""
        kps = Keypoints.from_cv(self.sift.detect(to_gray(image), None))
        order = np.argsort(-kps.scores, kind="stable")
        if self.max_keypoints and self.max_keypoints > 0:
            order = order[: self.max_keypoints]
        return kps.subset(order)


class GridDetector:
    """Keypoints on a regular grid every ``step`` px (dense matching), upright."""

    name = "grid"

    def __init__(self, step: int = 8, size: float = 16.0) -> None:
        if step < 1:
            raise ValueError(f"grid step must be >= 1, got {step}")
        self.step = step
        self.size = size

    def config(self) -> dict:
        return {"name": self.name, "grid_step": self.step}

    def detect(self, image: np.ndarray) -> Keypoints:
        h, w = image.shape[:2]
        off = (self.step - 1) / 2.0
        xs = np.arange(off, w - 0.5, self.step, dtype=np.float32)
        ys = np.arange(off, h - 0.5, self.step, dtype=np.float32)
        xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        n = len(xy)
        return Keypoints(
            xy,
            np.ones(n, np.float32),
            np.full(n, self.size, np.float32),
            np.zeros(n, np.float32),
            np.zeros(n, np.int32),
            measured=False,
        )


DETECTORS = {"dog": DoGDetector, "grid": GridDetector}


def make_detector(
    name: str, max_keypoints: int = 4096, grid_step: int = 8
) -> DoGDetector | GridDetector:
    """Build a detector by registry name."""
    if name == "dog":
        return DoGDetector(max_keypoints=max_keypoints)
    if name == "grid":
        return GridDetector(step=grid_step)
    raise ValueError(f"unknown detector {name!r}; choose from {sorted(DETECTORS)}")
