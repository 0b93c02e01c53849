"""``gift match``."""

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
    database_option,
    device_option,
    existing_file,
    max_distance_option,
    output_file,
    overwrite_option,
    quiet_option,
    ratio_option,
    renamed,
    shard_size_option,
    verify_error_option,
)
from .policy import fail, logger, setup_logging, usage_error


@click.command()
@click.argument("features", type=existing_file, required=False)
@click.option("--pairs", "pairs_path", type=existing_file, help="pairs file (default: all pairs)")
@click.option("-o", "--output", type=output_file, help="matches file (hloc HDF5 layout)")
@database_option(
    "COLMAP database: read features from it when FEATURES is not given, "
    "write matches and verified two-view geometries into it"
)
@colmap_schema_option
@ratio_option
@max_distance_option
@click.option(
    "--expect-descriptor",
    metavar="NAME",
    help="refuse features made with another descriptor (e.g. gift-xf, sift)",
)
@renamed("--descriptor", "--expect-descriptor")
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
    database: Path | None,
    colmap_schema: int | None,
    ratio: float | None,
    max_distance: float | None,
    expect_descriptor: str | None,
    verify_max_error: float,
    device: str,
    overwrite: bool,
    cluster: ClusterSpec | None,
    shard_size: int | None,
    quiet: bool,
) -> None:
    """FEATURES is a features file (gift extract -o); a rerun matches only the pairs not
    done, and again those whose keypoints changed."""
    from ..dispatch import match as run_match
    from ..io.colmap.verification import VerificationOptions
    from ..matching.mutual_nn import MatchConfig

    setup_logging(quiet)
    if features is None and database is None:
        usage_error("give a features file, or --database to match the features of a database")
    if output is None and database is None:
        usage_error("give an output: -o matches.h5 and/or --database db.db")
    if colmap_schema is not None and database is None:
        usage_error("--colmap-schema needs --database")
    if shard_size is not None and cluster is None:
        usage_error("--shard-size needs --cluster")
    if cluster is not None and features is None:
        usage_error("--cluster matches a features file: give FEATURES (from gift extract -o)")
    if database is not None:
        colmap_logging(quiet)
    report = run_match(
        features,
        output,
        pairs=pairs_path,
        colmap_db=database,
        colmap_schema=colmap_schema,
        config=MatchConfig(ratio, max_distance),
        descriptor=expect_descriptor,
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
