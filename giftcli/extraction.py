"""``gift extract``: detect and describe a folder of images into a features file."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from . import __version__
from .descriptors import LearnedDescriptor, SIFTDescriptor
from .detectors import DoGDetector, GridDetector, Keypoints
from .h5io import StagedH5Writer, features_datasets
from .images import ImageError, list_images, read_image, resize_max
from .networks import InputTooSmallError
from .progress import progress_bar

logger = logging.getLogger("giftcli")


@dataclass
class ImageFeatures:
    """Features of one image in original-image pixel-centre coordinates."""

    keypoints: Keypoints
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (W, H)


class FeatureSink(Protocol):
    """Where extracted features go: an HDF5 file or a COLMAP database."""

    def done_names(self) -> set[str]: ...
    def put(self, name: str, features: ImageFeatures) -> None: ...
    def close(self) -> None: ...


class H5FeatureSink:
    """Features into an hloc-layout HDF5 file, crash-safe and resumable."""

    def __init__(self, path: Path, attrs: dict, overwrite: bool = False) -> None:
        self.writer = StagedH5Writer(path, attrs, overwrite=overwrite)

    def done_names(self) -> set[str]:
        return self.writer.done_names()

    def put(self, name: str, features: ImageFeatures) -> None:
        kp = features.keypoints
        self.writer.put(
            name,
            features_datasets(kp.xy, features.descriptors, kp.scores, features.image_size),
        )

    def close(self) -> None:
        self.writer.close()


class TeeSink:
    """The same features into several sinks (e.g. HDF5 and a COLMAP database)."""

    def __init__(self, sinks: list[FeatureSink]) -> None:
        self.sinks = sinks

    def done_names(self) -> set[str]:
        return set.intersection(*(s.done_names() for s in self.sinks))

    def put(self, name: str, features: ImageFeatures) -> None:
        for s in self.sinks:
            s.put(name, features)

    def close(self) -> None:
        for s in self.sinks:
            s.close()


def describe_image(
    image: np.ndarray,
    detector: DoGDetector | GridDetector,
    descriptor: LearnedDescriptor | SIFTDescriptor,
    max_side: int | None = None,
) -> ImageFeatures:
    """Detect and describe one (H, W, 3) uint8 RGB image.

    Works on the image resized to ``max_side``; keypoints are mapped back to the
    original image (pixel-centre convention) and stay inside it.
    """
    h, w = image.shape[:2]
    work, scale = resize_max(image, max_side)
    keypoints = detector.detect(work)
    descriptors = descriptor.describe(work, keypoints)
    xy = (keypoints.xy.astype(np.float64) + 0.5) / scale - 0.5
    keypoints.xy = np.clip(xy, -0.5, [w - 0.5, h - 0.5]).astype(np.float32)
    keypoints.sizes = keypoints.sizes / np.float32(scale.mean())
    return ImageFeatures(keypoints, descriptors.astype(np.float32), (w, h))


def provenance(
    detector: DoGDetector | GridDetector,
    descriptor: LearnedDescriptor | SIFTDescriptor,
    max_side: int | None,
) -> dict:
    """Root attributes that say how a features file was made."""
    return {
        "gift_version": __version__,
        "detector": detector.name,
        "detector_config": json.dumps(detector.config(), sort_keys=True),
        "descriptor": descriptor.name,
        "descriptor_dim": int(descriptor.dim),
        "weights_sha256": descriptor.sha256,
        "precision": descriptor.precision,
        "resize_max": int(max_side or 0),
        "keypoint_convention": "pixel centre of the top-left pixel is (0, 0)",
    }


@dataclass
class ExtractReport:
    """What one extraction run did."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def extract_features(
    image_dir: Path,
    sink: FeatureSink,
    detector: DoGDetector | GridDetector,
    descriptor: LearnedDescriptor | SIFTDescriptor,
    max_side: int | None = None,
    image_list: Path | None = None,
    progress: bool = False,
) -> ExtractReport:
    """Extract features of every image under ``image_dir`` into ``sink``.

    Images already in the sink are skipped (resume). A bad image is reported in
    ``failed`` with a one-line reason and the others still get done; an image
    without keypoints is stored with empty arrays and listed in ``empty``.

    Raises:
        ImageError: ``image_dir`` holds no images (or the list names missing ones).
    """
    image_dir = Path(image_dir)
    names = list_images(image_dir, image_list)
    if not names:
        raise ImageError(f"{image_dir}: no images found (looked for jpg, png, ppm, ...)")
    report = ExtractReport()
    done = sink.done_names()
    todo = [n for n in names if n not in done]
    report.skipped = [n for n in names if n in done]
    if report.skipped:
        logger.info("%d of %d images already done, skipping them", len(done), len(names))
    try:
        with progress_bar(todo, "extract", progress) as bar:
            for name in bar:
                try:
                    image = read_image(image_dir / name)
                    feats = describe_image(image, detector, descriptor, max_side)
                except ImageError as e:
                    report.failed[name] = str(e)
                except InputTooSmallError as e:
                    h, w = image.shape[:2]
                    report.failed[name] = f"{image_dir / name}: {w}x{h} px is too small ({e})"
                if name in report.failed:
                    logger.error("%s", report.failed[name])
                    continue
                if len(feats.keypoints) == 0:
                    report.empty.append(name)
                    logger.warning("%s: no keypoints found; stored empty arrays", image_dir / name)
                sink.put(name, feats)
                report.done.append(name)
    finally:
        sink.close()
    return report
