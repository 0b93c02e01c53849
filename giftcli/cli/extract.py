"""``gift extract``."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from ..cluster.engine import ClusterSpec

from .common import (
    cluster_option,
    colmap_schema_option,
    device_option,
    fail,
    logger,
    precision_option,
    quiet_option,
    setup_logging,
    shard_size_option,
    usage_error,
)


@click.command()
@click.argument("image_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    help="features file (hloc HDF5 layout)",
)
@click.option(
    "--colmap-db",
    type=click.Path(dir_okay=False, path_type=Path),
    help="write into a COLMAP database instead of (or as well as) HDF5",
)
@colmap_schema_option
@click.option(
    "--image-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="file with one image name (relative to IMAGE_DIR) per line",
)
@click.option("--detector", type=click.Choice(["dog", "grid"]), default="dog", show_default=True)
@click.option(
    "--descriptor",
    type=click.Choice(["gift", "gift-dw", "gift-r", "sift", "vcnn"]),
    default="gift",
    show_default=True,
)
@click.option(
    "--max-keypoints",
    type=click.IntRange(min=1),
    default=4096,
    show_default=True,
    help="DoG: keep the strongest N",
)
@click.option(
    "--grid-step",
    type=click.IntRange(min=1),
    default=8,
    show_default=True,
    help="grid detector spacing in px",
)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=640,
    show_default=True,
    help="work on images downscaled to this longer side (0: full size); "
    "keypoints are always in original image coordinates",
)
@click.option(
    "--weights",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="weights folder with a manifest.json (default: the shipped weights)",
)
@click.option(
    "--max-memory",
    type=click.FloatRange(min=0, min_open=True),
    metavar="GB",
    help="refuse images whose description would need more (default: the memory "
    "available at the start; CPU only)",
)
@device_option
@precision_option
@click.option("--overwrite", is_flag=True, help="recompute every image, replace the output")
@cluster_option
@shard_size_option
@quiet_option
def extract(
    image_dir: Path,
    output: Path | None,
    colmap_db: Path | None,
    colmap_schema: int | None,
    image_list: Path | None,
    detector: str,
    descriptor: str,
    max_keypoints: int,
    grid_step: int,
    resize_max: int,
    weights: Path | None,
    max_memory: float | None,
    device: str,
    precision: str,
    overwrite: bool,
    cluster: ClusterSpec | None,
    shard_size: int | None,
    quiet: bool,
) -> None:
    """Detect keypoints and describe them for every image under IMAGE_DIR."""
    from ..descriptors import make_descriptor
    from ..detectors import make_detector
    from ..devices import resolve_device
    from ..extraction import H5FeatureSink, TeeSink, extract_features, provenance
    from ..memory import GB

    setup_logging(quiet)
    if output is None and colmap_db is None:
        usage_error("give an output: -o feats.h5 and/or --colmap-db db.db")
    if colmap_schema is not None and colmap_db is None:
        usage_error("--colmap-schema needs --colmap-db")
    if shard_size is not None and cluster is None:
        usage_error("--shard-size needs --cluster")
    det = make_detector(detector, max_keypoints=max_keypoints, grid_step=grid_step)
    desc = make_descriptor(descriptor, resolve_device(device), weights, precision)
    attrs = provenance(det, desc, resize_max)
    with contextlib.ExitStack() as stack:
        with contextlib.ExitStack() as opened:  # a sink that fails to open aborts those before
            sinks = []
            if output is not None:
                sinks.append(H5FeatureSink(output, attrs, overwrite=overwrite))
                opened.callback(sinks[-1].abort)
            if colmap_db is not None:
                from ..colmap_db import ColmapFeatureSink
                from ..colmap_schema import schema_kept

                schema = stack.enter_context(schema_kept(colmap_db, colmap_schema, overwrite))
                sinks.append(
                    ColmapFeatureSink(colmap_db, image_dir, attrs, overwrite, schema=schema)
                )
            opened.pop_all()
        sink = sinks[0] if len(sinks) == 1 else TeeSink(sinks)
        budget = None if max_memory is None else int(max_memory * GB)
        run = extract_features
        if cluster is not None:
            from ..cluster.driver import extract_on_cluster

            work = output or colmap_db
            run = functools.partial(
                extract_on_cluster,
                cluster,
                work,
                weights=weights,
                overwrite=overwrite,
                shard_size=shard_size,
            )
        report = run(image_dir, sink, det, desc, resize_max, image_list, not quiet, budget)
    logger.info(
        "extracted %d image(s), skipped %d already done, %d without keypoints, %d failed",
        len(report.done),
        len(report.skipped),
        len(report.empty),
        len(report.failed),
    )
    if report.failed:
        fail(f"{len(report.failed)} image(s) failed: " + ", ".join(sorted(report.failed)))
