"""``gift extract``: detect and describe a folder of images into a features file and/or
a COLMAP database."""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from .. import __version__
from ..features.memory_guard import GB, DescribeCost, available_bytes
from ..io.colmap.cameras import CameraOptions
from ..io.colmap.schema import schema_kept
from ..io.colmap.sinks import ColmapFeatureSink
from ..io.features_file import H5FeatureSink
from ..io.images import ImageError, list_images, read_image, resize_max, resized_size
from ..io.text_lists import name_problem
from ..model.networks import InputTooSmallError
from ..runtime.progress import progress_bar
from ..types import Descriptor, Detector, Features, FeatureSink
from .descriptors import load_descriptor
from .detectors import GridDetector, make_detector
from .presets import DEFAULT_PRESET, PRESETS, ExtractSettings

logger = logging.getLogger("giftcli")


class TeeSink:
    """The same features into several sinks (e.g. HDF5 and a COLMAP database).

    An image is done when every sink has it; one that only some sinks have goes to the
    others alone, so what a sink holds is never written again.
    """

    def __init__(self, sinks: list[FeatureSink]) -> None:
        self.sinks = sinks
        self._done = [s.done_names() for s in sinks]

    def done_names(self) -> set[str]:
        return set.intersection(*self._done)

    def put(self, name: str, features: Features) -> None:
        for sink, done in zip(self.sinks, self._done, strict=True):
            if name not in done:
                sink.put(name, features)
                done.add(name)

    def put_file(self, source: Path, names: list[str]) -> None:
        for sink, done in zip(self.sinks, self._done, strict=True):
            sink.put_file(source, names)  # (one that has some of them already keeps them)
            done.update(names)

    def close(self) -> None:
        for s in self.sinks:
            s.close()

    def abort(self) -> None:
        for s in self.sinks:
            s.abort()


def describe_image(
    image: np.ndarray, detector: Detector, descriptor: Descriptor, max_side: int | None = None
) -> Features:
    """Detect and describe one (H, W, 3) uint8 RGB image.

    Works on the image resized to ``max_side``; keypoints are mapped back to the
    original image (pixel-centre convention) and stay inside it.
    """
    h, w = image.shape[:2]
    work, scale = resize_max(image, max_side)
    keypoints = detector.detect(work)
    descriptors = descriptor.describe(work, keypoints)
    xy = (keypoints.xy.astype(np.float64) + 0.5) / scale - 0.5
    xy = np.clip(xy, -0.5, [w - 0.5, h - 0.5]).astype(np.float32)
    return Features(xy, descriptors.astype(np.float32), keypoints.scores, (w, h))


def provenance(detector: Detector, descriptor: Descriptor, max_side: int | None) -> dict:
    """Root attributes that say how a features file was made."""
    return {  # the descriptor first: a mismatch of it is the one to name
        "descriptor": descriptor.name,
        "descriptor_dim": int(descriptor.dim),
        "weights_sha256": descriptor.sha256,
        "precision": descriptor.precision,
        "detector": detector.name,
        "detector_config": json.dumps(detector.config(), sort_keys=True),
        "resize_max": int(max_side or 0),
        "gift_version": __version__,
        "keypoint_convention": "pixel centre of the top-left pixel is (0, 0)",
    }


@dataclass
class ExtractReport:
    """What one extraction run did, and the outputs it wrote."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    output: Path | None = None
    database: Path | None = None


def describe_cost(detector: Detector, descriptor: Descriptor) -> DescribeCost:
    """The memory one image's extraction takes with these (:mod:`giftcli.features.memory_guard`)."""
    if isinstance(detector, GridDetector):
        return DescribeCost(descriptor.name, keypoints_per_megapixel=1e6 / detector.step**2)
    if detector.max_keypoints:
        return DescribeCost(descriptor.name, max_keypoints=detector.max_keypoints)
    # DoG without a limit: one per 8x8 px bounds it (the demo scene's images: 1 per 11x11)
    return DescribeCost(descriptor.name, keypoints_per_megapixel=1e6 / 64)


def extract_features(
    image_dir: Path,
    sink: FeatureSink,
    detector: Detector,
    descriptor: Descriptor,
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
    :mod:`giftcli.features.memory_guard`) or more GPU memory than there is. An image
    without keypoints is stored with empty arrays and listed in ``empty``. After an
    error or an interrupt the sink is aborted (:meth:`FeatureSink.abort`), not closed.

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
        if memory_budget is None and descriptor.device.type == "cpu":
            memory_budget = available_bytes()
        cost = describe_cost(detector, descriptor)
        with progress_bar(todo, "extract", progress) as bar:
            for name in bar:
                path = image_dir / name
                try:
                    problem = name_problem(name)
                    if problem:
                        raise ImageError(f"{path}: {problem}")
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


class ExtractRun(Protocol):
    """What :func:`extract` runs in the sink it opened: :func:`extract_features`, or a
    function with its arguments (:mod:`giftcli.dispatch` gives the cluster's)."""

    def __call__(
        self,
        image_dir: Path,
        sink: FeatureSink,
        detector: Detector,
        descriptor: Descriptor,
        max_side: int | None,
        image_list: Path | None,
        progress: bool,
        memory_budget: int | None,
    ) -> ExtractReport: ...


def extract(
    image_dir: Path,
    output: Path | None = None,
    settings: ExtractSettings | str = DEFAULT_PRESET,
    *,
    colmap_db: Path | None = None,
    colmap_schema: int | None = None,
    cameras: CameraOptions = CameraOptions(),
    image_list: Path | None = None,
    weights: Path | None = None,
    device: torch.device | str = "auto",
    precision: str = "auto",
    max_memory_gb: float | None = None,
    overwrite: bool = False,
    progress: bool = False,
    run: ExtractRun = extract_features,
) -> ExtractReport:
    """Extract the features of a folder of images into a features file (``output``),
    a COLMAP database (``colmap_db``), or both; a rerun resumes.

    Args:
        image_dir: the images (searched recursively), or those of ``image_list``.
        output: the features file (hloc layout).
        settings: an :class:`ExtractSettings` or the name of one of :data:`PRESETS`.
        colmap_db, colmap_schema: the database and, for a new one, its schema (3 or 4).
        cameras: how the database's cameras of new images are made.
        weights: a weights folder with a ``manifest.json`` (default: the shipped one).
        device, precision: where and in which precision learned descriptors run.
        max_memory_gb: refuse images whose description would need more (CPU only).
        overwrite: recompute every image and replace the outputs.
        run: what extracts the images into the opened outputs (default: this process).

    Returns:
        The report, with the outputs it wrote (``output``, ``database``). Images that
        failed are listed in ``failed``; the others are done.

    Raises:
        ValueError: no output, or an unknown preset, descriptor or detector.
        GiftError: unusable input or outputs (the message names the file).
    """
    if output is None and colmap_db is None:
        raise ValueError("give an output: a features file and/or a COLMAP database")
    if isinstance(settings, str):
        if settings not in PRESETS:
            raise ValueError(f"unknown preset {settings!r}; choose from {sorted(PRESETS)}")
        settings = PRESETS[settings]
    descriptor = load_descriptor(settings.descriptor, device, weights, precision)
    detector = make_detector(
        settings.detector,
        max_keypoints=settings.max_keypoints,
        grid_step=settings.grid_step,
        one_per_location=not descriptor.uses_orientation,
        weights=weights,
        device=device,
    )
    attrs = provenance(detector, descriptor, settings.resize_max)
    with contextlib.ExitStack() as stack:
        with contextlib.ExitStack() as opened:  # a sink that fails to open aborts those before
            sinks: list[FeatureSink] = []
            if output is not None:
                sinks.append(H5FeatureSink(output, attrs, overwrite=overwrite))
                opened.callback(sinks[-1].abort)
            if colmap_db is not None:
                schema = stack.enter_context(schema_kept(colmap_db, colmap_schema, overwrite))
                sinks.append(
                    ColmapFeatureSink(
                        colmap_db, image_dir, attrs, overwrite, schema=schema, cameras=cameras
                    )
                )
            opened.pop_all()
        sink = sinks[0] if len(sinks) == 1 else TeeSink(sinks)
        budget = None if max_memory_gb is None else int(max_memory_gb * GB)
        report = run(
            image_dir, sink, detector, descriptor, settings.resize_max, image_list, progress, budget
        )
    report.output, report.database = output, colmap_db
    return report
