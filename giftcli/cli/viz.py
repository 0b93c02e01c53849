"""``gift viz``: pictures of matches and keypoints."""

from __future__ import annotations

from pathlib import Path

import click

from .options import (
    existing_dir,
    existing_file,
    output_file,
    quiet_option,
    renamed,
    verify_error_option,
)
from .policy import logger, setup_logging


@click.group()
def viz() -> None:
    """`viz matches` draws a pair's verified matches, `viz keypoints` an image's keypoints."""


@viz.command("matches")
@click.argument("image_dir", type=existing_dir)
@click.argument("features", type=existing_file)
@click.argument("matches_path", metavar="MATCHES", type=existing_file)
@click.argument("name0")
@click.argument("name1")
@click.option("-o", "--output", type=output_file, required=True, help="PNG to write")
@verify_error_option
@renamed("--threshold", "--verify-max-error", type=click.FloatRange(0, min_open=True))
@click.option(
    "--outliers", is_flag=True, help="draw the matches that fail verification too, in red"
)
@click.option(
    "--max-matches",
    type=click.IntRange(min=1),
    default=500,
    show_default=True,
    help="draw at most this many matches",
)
@quiet_option
def viz_matches(
    image_dir: Path,
    features: Path,
    matches_path: Path,
    name0: str,
    name1: str,
    output: Path,
    verify_max_error: float,
    outliers: bool,
    max_matches: int,
    quiet: bool,
) -> None:
    """Draw the matches of NAME0 and NAME1 that pass a fundamental-matrix RANSAC (green),
    labelled with the descriptor and the counts; --outliers adds the others (red)."""
    from ..evaluation.pictures import draw_matches
    from ..io.features_file import read_features
    from ..io.h5_reading import read_attrs
    from ..io.images import read_image, write_png
    from ..io.matches_file import read_pair_matches
    from ..sfm.relative_pose import fundamental_inliers

    setup_logging(quiet)
    k0 = read_features(features, name0).keypoints
    k1 = read_features(features, name1).keypoints
    idx, _ = read_pair_matches(matches_path, name0, name1, (k0, k1))
    p0, p1 = k0[idx[:, 0]], k1[idx[:, 1]]
    inliers = fundamental_inliers(p0, p1, verify_max_error)
    descriptor = read_attrs(features).get("descriptor", "features")
    if not outliers:
        p0, p1 = p0[inliers], p1[inliers]
    picture = draw_matches(
        read_image(image_dir / name0),
        read_image(image_dir / name1),
        p0,
        p1,
        inliers if outliers else None,
        max_matches,
        label=f"{descriptor}: {int(inliers.sum())} inliers of {len(idx)} matches",
    )
    write_png(output, picture)
    logger.info("%d matches, %d inliers; wrote %s", len(idx), int(inliers.sum()), output)


@viz.command("keypoints")
@click.argument("image_dir", type=existing_dir)
@click.argument("features", type=existing_file)
@click.argument("name")
@click.option("-o", "--output", type=output_file, required=True, help="PNG to write")
@quiet_option
def viz_keypoints(image_dir: Path, features: Path, name: str, output: Path, quiet: bool) -> None:
    """Draw the keypoints of image NAME."""
    from ..evaluation.pictures import draw_keypoints
    from ..io.features_file import read_features
    from ..io.images import read_image, write_png

    setup_logging(quiet)
    keypoints = read_features(features, name).keypoints
    write_png(output, draw_keypoints(read_image(image_dir / name), keypoints))
    logger.info("%d keypoints; wrote %s", len(keypoints), output)
