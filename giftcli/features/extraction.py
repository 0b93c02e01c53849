"""``gift extract``: detect and describe a folder of images into a features file."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from .. import __version__
from ..io.hdf5 import StagedH5Writer, features_datasets
from ..io.images import ImageError, list_images, read_image, resize_max, resized_size
from ..matching.pairs import valid_name
from ..model.networks import InputTooSmallError
from ..runtime.memory_guard import DescribeCost, available_bytes
from ..runtime.progress import progress_bar
from .descriptors import LearnedDescriptor, SIFTDescriptor
from .detectors import DoGDetector, GridDetector, Keypoints

logger = logging.getLogger("giftcli")


@dataclass
class ImageFeatures:
    """Features of one image in original-image pixel-centre coordinates."""

    keypoints: Keypoints
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (W, H)


class FeatureSink(Protocol):
    """Where extracted features go: an HDF5 file or a COLMAP database.

    A run ends with :meth:`close` when it is complete, or :meth:`abort` after an error
    or an interrupt (which keeps what is finished and never replaces an older output
    with a partial one).
    """

    def done_names(self) -> set[str]: ...
    def put(self, name: str, features: ImageFeatures) -> None: ...
    def close(self) -> None: ...
    def abort(self) -> None: ...


class H5FeatureSink:
    """Features into an hloc-layout HDF5 file, crash-safe and resumable."""

    def __init__(self, path: Path, attrs: dict, overwrite: bool = False) -> None:
        self.writer = StagedH5Writer(path, attrs, overwrite=overwrite, unit="image")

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

    def abort(self) -> None:
        self.writer.abort()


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

    def abort(self) -> None:
        for s in self.sinks:
            s.abort()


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


def describe_cost(
    detector: DoGDetector | GridDetector, descriptor: LearnedDescriptor | SIFTDescriptor
) -> DescribeCost:
    """The memory one image's extraction takes with these (:mod:`giftcli.runtime.memory_guard`)."""
    if isinstance(detector, GridDetector):
        return DescribeCost(descriptor.name, keypoints_per_megapixel=1e6 / detector.step**2)
    if detector.max_keypoints:
        return DescribeCost(descriptor.name, max_keypoints=detector.max_keypoints)
    # DoG without a limit: one per 8x8 px bounds it (the demo scene's images: 1 per 11x11)
    return DescribeCost(descriptor.name, keypoints_per_megapixel=1e6 / 64)


def _describe_device(descriptor: LearnedDescriptor | SIFTDescriptor) -> torch.device:
    if isinstance(descriptor, LearnedDescriptor):
        return next(descriptor.model.parameters()).device
    return torch.device("cpu")


def extract_features(
    image_dir: Path,
    sink: FeatureSink,
    detector: DoGDetector | GridDetector,
    descriptor: LearnedDescriptor | SIFTDescriptor,
    max_side: int | None = None,
    image_list: Path | None = None,
    progress: bool = False,
    memory_budget: int | None = None,
) -> ExtractReport:
    """Extract features of every image under ``image_dir`` into ``sink``; closes it.

    Images already in the sink are skipped (resume). A bad image is reported in
    ``failed`` with a one-line reason and the others still get done: a file that
    cannot be read, a name with whitespace (pairs files cannot hold it), an image
    whose description would need more than ``memory_budget`` bytes (default: the
    memory available at the start, when describing on the CPU; see
    :mod:`giftcli.runtime.memory_guard`) or more GPU memory than there is. An image without
    keypoints is stored with empty arrays and listed in ``empty``. After an error or
    an interrupt the sink is aborted (:meth:`FeatureSink.abort`), not closed.

    Raises:
        ImageError: ``image_dir`` holds no images (or the list names missing ones).
    """
    image_dir = Path(image_dir)
    report = ExtractReport()
    try:
        names = list_images(image_dir, image_list)
        if not names:
            raise ImageError(f"{image_dir}: no images found (looked for jpg, png, ppm, ...)")
        done = sink.done_names()
        todo = [n for n in names if n not in done]
        report.skipped = [n for n in names if n in done]
        if report.skipped:
            logger.info(
                "%d of %d images already done, skipping them", len(report.skipped), len(names)
            )
        if memory_budget is None and _describe_device(descriptor).type == "cpu":
            memory_budget = available_bytes()
        cost = describe_cost(detector, descriptor)
        with progress_bar(todo, "extract", progress) as bar:
            for name in bar:
                path = image_dir / name
                try:
                    if not valid_name(name):
                        raise ImageError(
                            f"{path}: the name has whitespace, which pairs files cannot "
                            "hold (COLMAP and hloc split their lines on it); rename the file"
                        )
                    image = read_image(path)
                    h, w = image.shape[:2]
                    if memory_budget is not None:
                        cost.check(path, w, h, max_side, memory_budget)
                    feats = describe_image(image, detector, descriptor, max_side)
                except ImageError as e:
                    report.failed[name] = str(e)
                except InputTooSmallError as e:
                    report.failed[name] = f"{path}: {w}x{h} px is too small ({e})"
                except torch.OutOfMemoryError:
                    ww, wh = resized_size(w, h, max_side)
                    report.failed[name] = (
                        f"{path}: out of GPU memory describing it at {ww}x{wh} px; "
                        "use a smaller --resize-max"
                    )
                if name in report.failed:
                    logger.error("%s", report.failed[name])
                    continue
                if len(feats.keypoints) == 0:
                    report.empty.append(name)
                    logger.warning("%s: no keypoints found; stored empty arrays", path)
                sink.put(name, feats)
                report.done.append(name)
    except BaseException:
        sink.abort()
        raise
    sink.close()
    return report
