"""``gift extract``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from ..cluster.engine import ClusterSpec

from ..features.presets import DEFAULT_PRESET, DEFAULT_SETTINGS, PRESETS
from .network_options import (
    descriptor_choice,
    descriptors_epilog,
    detector_option,
    precision_option,
    presets_epilog,
)
from .options import (
    camera_options,
    cluster_option,
    colmap_schema_option,
    database_option,
    device_option,
    existing_file,
    output_file,
    quiet_option,
    shard_size_option,
    weights_option,
)
from .policy import fail, logger, setup_logging, usage_error

SETTINGS = ("descriptor", "detector", "max_keypoints", "grid_step", "resize_max")
"""The options that :class:`giftcli.features.presets.ExtractSettings` holds."""


@click.command(epilog=descriptors_epilog + "\n\n" + presets_epilog)
@click.argument("image_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("-o", "--output", type=output_file, help="features file (hloc HDF5 layout)")
@database_option("COLMAP database to write the features into, instead of or besides -o")
@colmap_schema_option
@camera_options
@click.option(
    "--image-list",
    type=existing_file,
    help="file with one image name (relative to IMAGE_DIR) per line",
)
@click.option(
    "--preset",
    type=click.Choice(sorted(PRESETS)),
    default=DEFAULT_PRESET,
    show_default=True,
    help="named settings; the options below, when given, change them",
)
@detector_option
@click.option(
    "--descriptor",
    type=descriptor_choice,
    default=DEFAULT_SETTINGS.descriptor,
    show_default=True,
    help="what describes the keypoints (the list below)",
)
@click.option(
    "--max-keypoints",
    type=click.IntRange(min=1),
    default=DEFAULT_SETTINGS.max_keypoints,
    show_default=True,
    help="DoG: keep the strongest N",
)
@click.option(
    "--grid-step",
    type=click.IntRange(min=1),
    default=DEFAULT_SETTINGS.grid_step,
    show_default=True,
    help="grid detector spacing in px",
)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=DEFAULT_SETTINGS.resize_max,
    show_default=True,
    help="work on images downscaled to this longer side (0: full size); "
    "keypoints are always in original image coordinates",
)
@weights_option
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
@click.pass_context
def extract(
    ctx: click.Context,
    image_dir: Path,
    output: Path | None,
    database: Path | None,
    colmap_schema: int | None,
    camera_model: str,
    single_camera: bool,
    intrinsics: Path | None,
    image_list: Path | None,
    preset: str,
    weights: Path | None,
    max_memory: float | None,
    device: str,
    precision: str,
    overwrite: bool,
    cluster: ClusterSpec | None,
    shard_size: int | None,
    quiet: bool,
    **settings: object,
) -> None:
    """IMAGE_DIR is searched recursively for images (jpg, png, ppm, ...); a rerun
    resumes where a killed run stopped."""
    from dataclasses import replace

    from ..dispatch import extract as run_extract
    from ..io.colmap.cameras import CameraOptions
    from ..io.file_summary import summarize

    setup_logging(quiet)
    if output is None and database is None:
        usage_error("give an output: -o feats.h5 and/or --database db.db")
    for option, value in (
        ("--colmap-schema", colmap_schema),
        ("--intrinsics", intrinsics),
        ("--single-camera", single_camera or None),
    ):
        if value is not None and database is None:
            usage_error(f"{option} needs --database")
    if shard_size is not None and cluster is None:
        usage_error("--shard-size needs --cluster")
    given = {
        k: v
        for k, v in settings.items()
        if ctx.get_parameter_source(k) is not click.core.ParameterSource.DEFAULT
    }
    chosen = replace(PRESETS[preset], **given)
    report = run_extract(
        image_dir,
        output,
        chosen,
        colmap_db=database,
        colmap_schema=colmap_schema,
        cameras=CameraOptions(camera_model, single_camera, intrinsics),
        image_list=image_list,
        weights=weights,
        device=device,
        precision=precision,
        max_memory_gb=max_memory,
        overwrite=overwrite,
        progress=not quiet,
        cluster=cluster,
        shard_size=shard_size,
    )
    logger.info(
        "extracted %d image(s), skipped %d already done, %d without keypoints, %d failed",
        len(report.done),
        len(report.skipped),
        len(report.empty),
        len(report.failed),
    )
    for path in (p for p in (output, database) if p is not None):
        held = summarize(path)
        per_image = held["keypoints_per_image"] or {"min": 0, "median": 0, "max": 0}
        logger.info(
            "%s: %d image(s), %s descriptors on %s keypoints, %g per image (%d-%d)",
            path,
            held["images"],
            chosen.descriptor,
            chosen.detector,
            per_image["median"],
            per_image["min"],
            per_image["max"],
        )
    if report.failed:
        fail(f"{len(report.failed)} image(s) failed: " + ", ".join(sorted(report.failed)))
