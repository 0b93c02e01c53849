"""``gift pose-eval``."""

from __future__ import annotations

from pathlib import Path

import click

from ..features.presets import DEFAULT_SETTINGS
from ..sfm.relative_pose import DEFAULT_ESTIMATOR, DEFAULT_THRESHOLD_PX, ESTIMATORS
from .network_options import (
    descriptor_choice,
    descriptors_epilog,
    detector_option,
    precision_option,
)
from .options import (
    colmap_logging,
    device_option,
    existing_dir,
    existing_file,
    max_distance_option,
    output_dir_option,
    quiet_option,
    ratio_option,
    renamed,
    required,
    weights_option,
)
from .policy import logger, setup_logging, usage_error


@click.command("pose-eval", epilog=descriptors_epilog)
@click.argument("dataset", type=existing_dir)
@output_dir_option("folder for features, matches, pose_pairs.csv and pose_summary.json")
@click.option("--features", type=existing_file, help="reuse this features file")
@click.option("--matches", type=existing_file, help="reuse this matches file (needs --features)")
@click.option(
    "--pairs",
    "pair_mode",
    default="all",
    show_default=True,
    help="all, consecutive, or a pairs file",
)
@click.option(
    "--estimator",
    type=click.Choice(ESTIMATORS),
    default=DEFAULT_ESTIMATOR,
    show_default=True,
    help="the essential-matrix RANSAC: pycolmap's, PoseLib's (LO-RANSAC) or OpenCV's",
)
@click.option(
    "--pose-max-error",
    type=click.FloatRange(0, min_open=True),
    default=DEFAULT_THRESHOLD_PX,
    show_default=True,
    help="relative-pose RANSAC: the largest epipolar error (px of the images as described, "
    "see --resize-max) of an inlier",
)
@renamed("--threshold", "--pose-max-error", type=click.FloatRange(0, min_open=True))
@detector_option
@click.option(
    "--descriptor",
    type=descriptor_choice,
    help=f"descriptor to extract with (default: {DEFAULT_SETTINGS.descriptor}); with --features, "
    "the one they must have",
)
@click.option(
    "--max-keypoints",
    type=click.IntRange(min=1),
    default=DEFAULT_SETTINGS.max_keypoints,
    show_default=True,
    help="DoG: keep the strongest N per image",
)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=DEFAULT_SETTINGS.resize_max,
    show_default=True,
    help="extract on images downscaled to this longer side (0: full size)",
)
@weights_option
@ratio_option
@max_distance_option
@device_option
@precision_option
@click.option("--overwrite", is_flag=True, help="remake the features and matches it made before")
@quiet_option
def pose_eval(
    dataset: Path,
    output_dir: Path | None,
    features: Path | None,
    matches: Path | None,
    pair_mode: str,
    estimator: str,
    pose_max_error: float,
    detector: str,
    descriptor: str | None,
    max_keypoints: int,
    resize_max: int,
    weights: Path | None,
    ratio: float | None,
    max_distance: float | None,
    device: str,
    precision: str,
    overwrite: bool,
    quiet: bool,
) -> None:
    """DATASET is a sequence (images/ with Strecha .camera files, or images/ and a COLMAP
    model in sparse/) or a folder of such sequences.
    """
    from ..evaluation.pose_eval import PAIR_MODES, PoseEvalConfig, evaluate_poses
    from ..evaluation.pose_metrics import format_table
    from ..features.presets import ExtractSettings
    from ..matching.mutual_nn import MatchConfig
    from ..runtime.devices import resolve_device

    setup_logging(quiet)
    required(output_dir, "--output-dir")
    if matches is not None and features is None:
        usage_error("--matches needs the --features it was made from")
    if pair_mode not in PAIR_MODES and not Path(pair_mode).is_file():
        usage_error(f"--pairs: {pair_mode!r} is neither {' nor '.join(PAIR_MODES)} nor a file")
    colmap_logging(quiet)
    resolve_device(device)  # a device that is not there fails before any work
    config = PoseEvalConfig(
        pairs=pair_mode,
        estimator=estimator,
        threshold_px=pose_max_error,
        matcher=MatchConfig(ratio, max_distance),
        extraction=ExtractSettings(
            descriptor or DEFAULT_SETTINGS.descriptor,
            detector,
            max_keypoints,
            resize_max=resize_max,
        ),
        weights=weights,
        expected_descriptor=descriptor,
        device=device,
        precision=precision,
    )
    report = evaluate_poses(
        dataset,
        output_dir,
        config,
        features=features,
        matches=matches,
        progress=not quiet,
        overwrite=overwrite,
    )
    click.echo(format_table(report.summaries))
    logger.info("per-pair results in %s, summary in %s", report.pairs_csv, report.summary_json)
