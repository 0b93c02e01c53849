"""``gift pairs`` and ``gift match``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from ..cluster.engine import ClusterSpec

from .options import (
    cluster_option,
    colmap_logging,
    colmap_schema_option,
    device_option,
    existing_file,
    max_distance_option,
    output_file,
    overwrite_option,
    quiet_option,
    ratio_option,
    shard_size_option,
    verify_error_option,
)
from .policy import fail, logger, setup_logging, usage_error


@click.command()
@click.argument("source", type=click.Path(exists=True, path_type=Path))
@click.option("-o", "--output", type=output_file, required=True, help="pairs file to write")
@click.option("--exhaustive", is_flag=True, help="every pair of images (the default)")
@click.option(
    "--sequential",
    type=click.IntRange(min=1),
    metavar="N",
    help="each image with the next N images in order (video)",
)
@click.option(
    "--retrieval",
    type=click.IntRange(min=1),
    metavar="K",
    help="each image with its K most similar images by a global descriptor (VLAD) of its "
    "features; SOURCE must be a features file; with --sequential, both sets of pairs",
)
@quiet_option
def pairs(
    source: Path,
    output: Path,
    exhaustive: bool,
    sequential: int | None,
    retrieval: int | None,
    quiet: bool,
):
    """Write a pairs file for the images of SOURCE.

    SOURCE is a folder of images, a features file, or a text list of image names
    (one per line; its order is the sequence order for --sequential).
    """
    from ..matching.pairs import make_pairs, read_image_names

    setup_logging(quiet)
    if exhaustive and (sequential or retrieval):
        usage_error("--exhaustive pairs every image already: drop --sequential / --retrieval")
    names = read_image_names(source)
    if len(names) < 2:  # an empty pairs file would only fail later, at match
        fail(f"{source}: only one image ({names[0]}): a pair needs two")
    made = make_pairs(source, output, sequential=sequential, retrieval=retrieval)
    count = len({n for pair in made for n in pair})
    logger.info("wrote %d pairs of %d images to %s", len(made), count, output)


@click.command()
@click.argument("features", type=existing_file, required=False)
@click.option("--pairs", "pairs_path", type=existing_file, help="pairs file (default: all pairs)")
@click.option("-o", "--output", type=output_file, help="matches file (hloc HDF5 layout)")
@click.option(
    "--colmap-db",
    type=output_file,
    help="COLMAP database: read features from it when FEATURES is not given, "
    "write matches and verified two-view geometries into it",
)
@colmap_schema_option
@ratio_option
@max_distance_option
@click.option("--descriptor", help="refuse features made with another descriptor (e.g. gift, sift)")
@verify_error_option
@device_option
@overwrite_option
@cluster_option
@shard_size_option
@quiet_option
def match(
    features: Path | None,
    pairs_path: Path | None,
    output: Path | None,
    colmap_db: Path | None,
    colmap_schema: int | None,
    ratio: float | None,
    max_distance: float | None,
    descriptor: str | None,
    verify_max_error: float,
    device: str,
    overwrite: bool,
    cluster: ClusterSpec | None,
    shard_size: int | None,
    quiet: bool,
) -> None:
    """Mutual nearest-neighbour matching of FEATURES over image pairs."""
    from ..dispatch import match as run_match
    from ..io.colmap.verification import VerificationOptions
    from ..matching.mutual_nn import MatchConfig

    setup_logging(quiet)
    if features is None and colmap_db is None:
        usage_error("give a features file, or --colmap-db to match the features of a database")
    if output is None and colmap_db is None:
        usage_error("give an output: -o matches.h5 and/or --colmap-db db.db")
    if colmap_schema is not None and colmap_db is None:
        usage_error("--colmap-schema needs --colmap-db")
    if shard_size is not None and cluster is None:
        usage_error("--shard-size needs --cluster")
    if cluster is not None and features is None:
        usage_error("--cluster matches a features file: give FEATURES (from gift extract -o)")
    if colmap_db is not None:
        colmap_logging(quiet)
    report = run_match(
        features,
        output,
        pairs=pairs_path,
        colmap_db=colmap_db,
        colmap_schema=colmap_schema,
        config=MatchConfig(ratio, max_distance),
        descriptor=descriptor,
        verification=VerificationOptions(verify_max_error),
        device=device,
        overwrite=overwrite,
        progress=not quiet,
        cluster=cluster,
        shard_size=shard_size,
    )
    logger.info(
        "matched %d pair(s) (median %d matches), skipped %d already done",
        report.done,
        report.median_matches,
        report.skipped,
    )
    if report.failed:
        fail(
            f"{len(report.failed)} image(s) with unusable features, their pairs not matched: "
            + ", ".join(sorted(report.failed))
        )
