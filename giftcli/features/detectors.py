"""Keypoint detectors: DoG (OpenCV SIFT's detector), XFeat's and a regular grid, by name."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..io.images import to_gray
from ..model.weights import load_xfeat_net
from ..model.xfeat import XFEAT, detect_keypoints, keypoint_heatmap, xfeat_input
from ..runtime.devices import resolve_device
from ..types import Keypoints


class DoGDetector:
    """Difference-of-Gaussians keypoints from OpenCV's SIFT, sub-pixel accurate.

    ``enable_precise_upscale`` removes OpenCV's quarter-pixel bias from the upsampled
    first octave. OpenCV returns one keypoint per dominant orientation, so a spot with
    several orientations comes several times at the same position; with
    ``one_per_location`` (for descriptors that ignore orientation, whose descriptors of
    such copies are identical) only the strongest of them is kept, before the
    ``max_keypoints`` strongest responses are taken.
    """

    name = "dog"

    def __init__(
        self,
        max_keypoints: int = 4096,
        contrast_threshold: float = 0.01,
        one_per_location: bool = False,
    ) -> None:
        self.max_keypoints = max_keypoints
        self.contrast_threshold = contrast_threshold
        self.one_per_location = one_per_location
        self.sift = cv2.SIFT_create(
            contrastThreshold=contrast_threshold, enable_precise_upscale=True
        )

    @classmethod
    def from_options(
        cls,
        max_keypoints: int = 4096,
        contrast_threshold: float = 0.01,
        one_per_location: bool = False,
        **_: object,
    ) -> DoGDetector:
        """Build from :func:`make_detector`'s options (those of other detectors ignored)."""
        return cls(max_keypoints, contrast_threshold, one_per_location)

    def config(self) -> dict:
        """Every setting that changes the keypoints (stored as features-file provenance)."""
        return {
            "name": self.name,
            "max_keypoints": self.max_keypoints,
            "contrast_threshold": self.contrast_threshold,
            "one_per_location": self.one_per_location,
        }

    def detect(self, image: np.ndarray) -> Keypoints:
        """(H, W, 3) uint8 RGB -> keypoints, strongest first."""
        kps = Keypoints.from_cv(self.sift.detect(to_gray(image), None))
        order = np.argsort(-kps.scores, kind="stable")
        if self.one_per_location and len(order):
            _, first = np.unique(kps.xy[order], axis=0, return_index=True)
            order = order[np.sort(first)]
        if self.max_keypoints and self.max_keypoints > 0:
            order = order[: self.max_keypoints]
        return kps.subset(order)


class GridDetector:
    """Keypoints on a regular grid every ``step`` px (dense matching), upright, all of
    diameter ``size`` px (a placeholder: nothing measured it)."""

    name = "grid"

    def __init__(self, step: int = 8, size: float = 16.0) -> None:
        if step < 1:
            raise ValueError(f"grid step must be >= 1, got {step}")
        self.step = step
        self.size = size

    @classmethod
    def from_options(cls, grid_step: int = 8, grid_size: float = 16.0, **_: object) -> GridDetector:
        """Build from :func:`make_detector`'s options (those of other detectors ignored)."""
        return cls(grid_step, grid_size)

    def config(self) -> dict:
        """Every setting that changes the keypoints (stored as features-file provenance)."""
        return {"name": self.name, "grid_step": self.step, "grid_size": self.size}

    def detect(self, image: np.ndarray) -> Keypoints:
        h, w = image.shape[:2]
        off = (self.step - 1) / 2.0
        xs = np.arange(off, w - 0.5, self.step, dtype=np.float32)
        ys = np.arange(off, h - 0.5, self.step, dtype=np.float32)
        return Keypoints.from_xy(np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2), self.size)


class XFeatDetector:
    """XFeat's own keypoints (its keypoint and reliability heads, upright, unmeasured).

    As XFeat detects: on the image resized to a multiple of 32 px, 5x5 local maxima of
    the keypoint probability above ``threshold``, the ``max_keypoints`` best by
    probability x reliability, mapped back to the image's pixels. Sizes are the
    placeholder of :meth:`Keypoints.from_xy` (``measured`` is False).
    """

    name = XFEAT

    def __init__(
        self,
        max_keypoints: int = 4096,
        threshold: float = 0.05,
        weights: Path | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.max_keypoints = max_keypoints
        self.threshold = threshold
        self.device = resolve_device(device)
        self.net, self.sha256 = load_xfeat_net(self.device, weights)

    @classmethod
    def from_options(
        cls,
        max_keypoints: int = 4096,
        weights: Path | None = None,
        device: torch.device | str = "cpu",
        **_: object,
    ) -> XFeatDetector:
        """Build from :func:`make_detector`'s options (those of other detectors ignored)."""
        return cls(max_keypoints, weights=weights, device=device)

    def config(self) -> dict:
        """Every setting that changes the keypoints (stored as features-file provenance)."""
        return {
            "name": self.name,
            "max_keypoints": self.max_keypoints,
            "threshold": self.threshold,
            "weights_sha256": self.sha256,
        }

    @torch.no_grad()
    def detect(self, image: np.ndarray) -> Keypoints:
        """(H, W, 3) uint8 RGB -> keypoints, strongest first."""
        resized, rx, ry = xfeat_input(image, self.device)
        _, logits, reliability = self.net(resized)
        top_k = self.max_keypoints if self.max_keypoints > 0 else logits[0, 0].numel() * 64
        xy, scores = detect_keypoints(keypoint_heatmap(logits), reliability, top_k, self.threshold)
        kps = Keypoints.from_xy(xy.cpu().numpy() * np.float32([rx, ry]))
        kps.scores = scores.cpu().numpy().astype(np.float32)
        return kps


DETECTORS = {"dog": DoGDetector, XFEAT: XFeatDetector, "grid": GridDetector}
"""The detectors by name (``--detector``)."""


def make_detector(name: str, **options: object) -> DoGDetector | XFeatDetector | GridDetector:
    """Build a detector by registry name from the options that apply to it
    (``max_keypoints``, ``contrast_threshold``, ``one_per_location`` for DoG;
    ``max_keypoints``, ``weights`` (a weights folder) and ``device`` for XFeat;
    ``grid_step``, ``grid_size`` for the grid).

    Raises:
        ValueError: an unknown name.
    """
    if name not in DETECTORS:
        raise ValueError(f"unknown detector {name!r}; choose from {sorted(DETECTORS)}")
    return DETECTORS[name].from_options(**options)
