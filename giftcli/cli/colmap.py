"""``gift import-colmap`` and ``gift reconstruct``."""

from __future__ import annotations

from pathlib import Path

import click

from .options import (
    camera_options,
    colmap_logging,
    colmap_schema_option,
    existing_dir,
    existing_file,
    output_dir,
    output_dir_option,
    output_file,
    overwrite_option,
    quiet_option,
    required,
    verify_error_option,
)
from .policy import logger, setup_logging, usage_error


@click.command("import-colmap")
@click.argument("features", type=existing_file)
@click.argument("matches", type=existing_file)
@click.option("--database", type=output_file, required=True, help="COLMAP database to create")
@click.option("--image-dir", type=existing_dir, help="the images (EXIF focal lengths, colours)")
@click.option(
    "--pairs", "pairs_path", type=existing_file, help="import these pairs (default: all matched)"
)
@camera_options
@verify_error_option
@click.option(
    "--min-inliers",
    type=click.IntRange(min=5),
    default=15,
    show_default=True,
    help="fewest verified matches for a pair to count",
)
@click.option(
    "--reconstruct",
    "reconstruct_to",
    type=output_dir,
    help="then run incremental mapping and write the model to this folder",
)
@colmap_schema_option
@overwrite_option
@quiet_option
def import_colmap(
    features: Path,
    matches: Path,
    database: Path,
    image_dir: Path | None,
    pairs_path: Path | None,
    camera_model: str,
    single_camera: bool,
    intrinsics: Path | None,
    verify_max_error: float,
    min_inliers: int,
    reconstruct_to: Path | None,
    colmap_schema: int | None,
    overwrite: bool,
    quiet: bool,
) -> None:
    """FEATURES and MATCHES are the files of gift extract -o and gift match -o (or
    hloc's); their keypoints must agree (each matched pair stores their digests)."""
    from ..io.colmap.cameras import CameraOptions
    from ..io.colmap.verification import VerificationOptions
    from ..sfm.colmap_import import import_colmap as run_import

    setup_logging(quiet)
    if reconstruct_to is not None and image_dir is None:
        usage_error("--reconstruct needs --image-dir")
    colmap_logging(quiet)
    report = run_import(
        features,
        matches,
        database,
        image_dir,
        cameras=CameraOptions(camera_model, single_camera, intrinsics),
        pairs=pairs_path,
        verification=VerificationOptions(verify_max_error, min_inliers),
        overwrite=overwrite,
        schema=colmap_schema,
    )
    logger.info(
        "%s: %d images, %d matched pairs (%d matches), %d verified pairs (%d inliers)",
        report.database,
        report.num_images,
        report.num_pairs,
        report.num_matches,
        report.num_verified_pairs,
        report.num_inlier_matches,
    )
    if reconstruct_to is not None:
        _reconstruct(database, image_dir, reconstruct_to, overwrite=overwrite)


def _reconstruct(database: Path, image_dir: Path, output: Path, **options: object) -> None:
    from ..sfm.reconstruction import reconstruct as run_mapping

    report = run_mapping(database, image_dir, output, **options)
    logger.info(
        "model in %s: %d of %d images registered, %d points, mean reprojection error %.2f px",
        report.output,
        report.num_registered,
        report.num_images,
        report.num_points3D,
        report.mean_reprojection_error,
    )
    if report.unregistered:
        logger.warning("not registered: %s", ", ".join(report.unregistered))


@click.command()
@click.argument("database_argument", metavar="[DATABASE]", type=existing_file, required=False)
@click.option(
    "--database",
    type=existing_file,
    help="COLMAP database with verified pairs (import-colmap)  [required]",
)
@click.option("--image-dir", type=existing_dir, required=True, help="the images")
@output_dir_option("folder for the model (the largest one COLMAP's mapper makes)")
@click.option(
    "--min-model-size",
    type=click.IntRange(min=2),
    default=3,
    show_default=True,
    help="fewest registered images for a model to be kept",
)
@click.option(
    "--refine-intrinsics/--fixed-intrinsics",
    default=True,
    show_default=True,
    help="let bundle adjustment refine focal length and distortion",
)
@click.option("--text", is_flag=True, help="write the model as .txt instead of .bin")
@overwrite_option
@quiet_option
def reconstruct(
    database_argument: Path | None,
    database: Path | None,
    image_dir: Path,
    output_dir: Path | None,
    min_model_size: int,
    refine_intrinsics: bool,
    text: bool,
    overwrite: bool,
    quiet: bool,
) -> None:
    """The database as a positional DATABASE is the old spelling of --database."""
    setup_logging(quiet)
    if database_argument is not None:
        if database is not None:
            usage_error("give the database once: --database DB")
        logger.warning("a positional DATABASE is now --database DATABASE; the old form goes")
        database = database_argument
    required(database, "--database")
    required(output_dir, "--output-dir")
    colmap_logging(quiet)
    _reconstruct(
        database,
        image_dir,
        output_dir,
        min_model_size=min_model_size,
        refine_intrinsics=refine_intrinsics,
        text=text,
        overwrite=overwrite,
    )
