"""``gift pairs``, ``match``, ``import-colmap``, ``reconstruct``, ``pose-eval`` and ``viz``."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from ..cluster.engine import ClusterSpec

from ..relative_pose import DEFAULT_THRESHOLD_PX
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

existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
existing_dir = click.Path(exists=True, file_okay=False, path_type=Path)
output_file = click.Path(dir_okay=False, path_type=Path)


def _colmap_logging(quiet: bool) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2 if quiet else 1  # COLMAP's INFO lines are noise here


ratio_option = click.option(
    "--ratio", type=click.FloatRange(0, 1, min_open=True), help="Lowe ratio test (e.g. 0.8)"
)
max_distance_option = click.option(
    "--max-distance",
    type=click.FloatRange(0, min_open=True),
    help="drop matches farther apart than this L2 distance (unit descriptors: 0..2)",
)
verify_error_option = click.option(
    "--verify-max-error",
    type=click.FloatRange(0, min_open=True),
    default=4.0,
    show_default=True,
    help="COLMAP geometric verification RANSAC threshold (px)",
)
overwrite_option = click.option("--overwrite", is_flag=True, help="replace existing output")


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
@quiet_option
def pairs(source: Path, output: Path, exhaustive: bool, sequential: int | None, quiet: bool):
    """Write a pairs file for the images of SOURCE.

    SOURCE is a folder of images, a features file, or a text list of image names
    (one per line; its order is the sequence order for --sequential).
    """
    from ..pairs import pairs_exhaustive, pairs_sequential, read_image_names, write_pairs

    setup_logging(quiet)
    if exhaustive and sequential:
        usage_error("choose one of --exhaustive and --sequential N")
    names = read_image_names(source)
    made = pairs_sequential(names, sequential) if sequential else pairs_exhaustive(names)
    write_pairs(output, made)
    logger.info("wrote %d pairs of %d images to %s", len(made), len(names), output)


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
    from ..devices import resolve_device
    from ..match_features import (
        H5FeatureSource,
        H5MatchSink,
        match_pairs,
        match_provenance,
        validate_match_input,
    )
    from ..matching import MatchConfig
    from ..pairs import pairs_exhaustive, read_pairs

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
    if output is not None and features is not None and output.resolve() == features.resolve():
        fail(f"{output}: the matches would overwrite the features; choose another -o")
    with contextlib.ExitStack() as stack:
        config = MatchConfig(ratio, max_distance)
        if colmap_db is not None:
            from ..colmap_schema import schema_kept

            # First in, last out: after every pycolmap connection below has closed.
            stack.enter_context(schema_kept(colmap_db, colmap_schema))
        if features is not None:
            source = H5FeatureSource(features)
        else:
            from ..colmap_db import ColmapFeatureSource

            _colmap_logging(quiet)
            source = ColmapFeatureSource(colmap_db)
            stack.callback(source.close)  # no pycolmap connection may outlive the command
        if pairs_path is not None:
            pair_list, where = read_pairs(pairs_path), str(pairs_path)
        else:
            pair_list, where = pairs_exhaustive(source.names()), "the exhaustive pairs"
        shapes = validate_match_input(source, pair_list, where, descriptor)
        sinks = []
        with contextlib.ExitStack() as opened:  # a sink that fails to open aborts those before
            if output is not None:
                attrs = match_provenance(source.attrs, config)
                sinks.append(H5MatchSink(output, attrs, overwrite=overwrite))
                opened.callback(sinks[-1].abort)
            if colmap_db is not None:
                from ..colmap_db import ColmapMatchSink, VerificationOptions

                _colmap_logging(quiet)
                used = {n for p in pair_list for n in p}
                counts = {n: shapes[n][0] for n in used}
                options = VerificationOptions(verify_max_error)
                sinks.append(ColmapMatchSink(colmap_db, counts, options))
            opened.pop_all()
        run = match_pairs
        if cluster is not None:
            from ..cluster.driver import match_on_cluster

            run = functools.partial(
                match_on_cluster,
                cluster,
                output or colmap_db,
                overwrite=overwrite,
                shard_size=shard_size,
            )
        report = run(source, pair_list, sinks, config, resolve_device(device), progress=not quiet)
    counts = report.num_matches
    logger.info(
        "matched %d pair(s) (median %d matches), skipped %d already done",
        report.done,
        sorted(counts)[len(counts) // 2] if counts else 0,
        report.skipped,
    )


@click.command("import-colmap")
@click.argument("features", type=existing_file)
@click.argument("matches", type=existing_file)
@click.option("--database", type=output_file, required=True, help="COLMAP database to create")
@click.option("--image-dir", type=existing_dir, help="the images (EXIF focal lengths, colours)")
@click.option(
    "--pairs", "pairs_path", type=existing_file, help="import these pairs (default: all matched)"
)
@click.option(
    "--camera-model",
    type=click.Choice(["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]),
    default="SIMPLE_RADIAL",
    show_default=True,
)
@click.option("--single-camera", is_flag=True, help="one camera shared by all images")
@click.option(
    "--intrinsics",
    type=existing_file,
    help="known cameras, lines 'NAME MODEL WIDTH HEIGHT PARAMS...' (hloc's format)",
)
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
    type=click.Path(file_okay=False, path_type=Path),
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
    """Write FEATURES and MATCHES into a new COLMAP database and verify the pairs."""
    from ..colmap_db import VerificationOptions
    from ..colmap_db import import_colmap as run_import
    from ..colmap_schema import DEFAULT_SCHEMA
    from ..pairs import read_pairs

    setup_logging(quiet)
    if reconstruct_to is not None and image_dir is None:
        usage_error("--reconstruct needs --image-dir")
    _colmap_logging(quiet)
    report = run_import(
        features,
        matches,
        database,
        image_dir,
        camera_model,
        single_camera,
        intrinsics,
        read_pairs(pairs_path) if pairs_path else None,
        VerificationOptions(verify_max_error, min_inliers),
        overwrite,
        colmap_schema or DEFAULT_SCHEMA,
        pairs_where=str(pairs_path),
    )
    logger.info(
        "%s: %d images, %d matched pairs (%d matches), %d verified pairs (%d inliers)",
        database,
        report.num_images,
        report.num_pairs,
        report.num_matches,
        report.num_verified_pairs,
        report.num_inlier_matches,
    )
    if reconstruct_to is not None:
        _reconstruct(database, image_dir, reconstruct_to, 3, True, False, overwrite)


def _reconstruct(
    database: Path,
    image_dir: Path,
    output: Path,
    min_model_size: int,
    refine_intrinsics: bool,
    text: bool,
    overwrite: bool,
) -> None:
    from ..reconstruction import reconstruct as run_mapping

    report = run_mapping(
        database,
        image_dir,
        output,
        min_model_size=min_model_size,
        refine_intrinsics=refine_intrinsics,
        text=text,
        overwrite=overwrite,
    )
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
@click.argument("database", type=existing_file)
@click.option("--image-dir", type=existing_dir, required=True, help="the images")
@click.option(
    "-o",
    "--output",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="folder for the model",
)
@click.option("--min-model-size", type=click.IntRange(min=2), default=3, show_default=True)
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
    database: Path,
    image_dir: Path,
    output: Path,
    min_model_size: int,
    refine_intrinsics: bool,
    text: bool,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Incremental mapping (COLMAP) on DATABASE; writes the largest model."""
    setup_logging(quiet)
    _colmap_logging(quiet)
    _reconstruct(database, image_dir, output, min_model_size, refine_intrinsics, text, overwrite)


@click.command("pose-eval")
@click.argument("dataset", type=existing_dir)
@click.option(
    "-o",
    "--output",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="folder for features, matches, pose_pairs.csv and pose_summary.json",
)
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
    "--estimator", type=click.Choice(["pycolmap", "opencv"]), default="pycolmap", show_default=True
)
@click.option(
    "--threshold",
    type=click.FloatRange(0, min_open=True),
    default=DEFAULT_THRESHOLD_PX,
    show_default=True,
    help="RANSAC threshold (px)",
)
@click.option("--detector", type=click.Choice(["dog", "grid"]), default="dog", show_default=True)
@click.option(
    "--descriptor",
    type=click.Choice(["gift", "gift-dw", "gift-r", "sift", "vcnn"]),
    help="descriptor to extract with (default: gift); with --features, the one they must have",
)
@click.option("--max-keypoints", type=click.IntRange(min=1), default=4096, show_default=True)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=640,
    show_default=True,
    help="extract on images downscaled to this longer side (0: full size)",
)
@click.option("--weights", type=existing_dir, help="weights folder with a manifest.json")
@ratio_option
@max_distance_option
@device_option
@precision_option
@click.option("--overwrite", is_flag=True, help="remake the features and matches it made before")
@quiet_option
def pose_eval(
    dataset: Path,
    output: Path,
    features: Path | None,
    matches: Path | None,
    pair_mode: str,
    estimator: str,
    threshold: float,
    detector: str,
    descriptor: str,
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
    """Relative-pose errors of matched features on a posed DATASET.

    DATASET is a sequence (images/ with Strecha .camera files, or images/ and a COLMAP
    model in sparse/) or a folder of such sequences.
    """
    from ..descriptors import make_descriptor
    from ..detectors import make_detector
    from ..devices import resolve_device
    from ..matching import MatchConfig
    from ..pose_eval import PAIR_MODES, Extractor, evaluate_dataset, format_table

    setup_logging(quiet)
    if matches is not None and features is None:
        usage_error("--matches needs the --features it was made from")
    if pair_mode not in PAIR_MODES and not Path(pair_mode).is_file():
        usage_error(f"--pairs: {pair_mode!r} is neither {' nor '.join(PAIR_MODES)} nor a file")
    _colmap_logging(quiet)
    torch_device = resolve_device(device)
    extractor = None
    if features is None:
        extractor = Extractor(
            make_detector(detector, max_keypoints=max_keypoints),
            make_descriptor(descriptor or "gift", torch_device, weights, precision),
            resize_max,
        )
    _, summaries = evaluate_dataset(
        dataset,
        output,
        extractor,
        MatchConfig(ratio, max_distance),
        pair_mode,
        estimator,
        threshold,
        features,
        matches,
        descriptor,
        torch_device,
        progress=not quiet,
        overwrite=overwrite,
    )
    click.echo(format_table(summaries))
    logger.info(
        "per-pair results in %s, summary in %s",
        output / "pose_pairs.csv",
        output / "pose_summary.json",
    )


@click.group()
def viz() -> None:
    """Pictures of matches and keypoints (PNG)."""


@viz.command("matches")
@click.argument("image_dir", type=existing_dir)
@click.argument("features", type=existing_file)
@click.argument("matches_path", metavar="MATCHES", type=existing_file)
@click.argument("name0")
@click.argument("name1")
@click.option("-o", "--output", type=output_file, required=True, help="PNG to write")
@click.option(
    "--threshold",
    type=click.FloatRange(0, min_open=True),
    default=2.0,
    show_default=True,
    help="fundamental-matrix RANSAC threshold (px) that splits inliers from outliers",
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
    threshold: float,
    max_matches: int,
    quiet: bool,
) -> None:
    """Draw the matches of NAME0 and NAME1: inliers green, outliers red."""
    from ..h5io import read_features
    from ..images import read_image
    from ..match_features import read_pair_matches
    from ..relative_pose import fundamental_inliers
    from ..viz import draw_matches, write_png

    setup_logging(quiet)
    k0 = read_features(features, name0).keypoints
    k1 = read_features(features, name1).keypoints
    idx, _ = read_pair_matches(matches_path, name0, name1, (len(k0), len(k1)))
    p0, p1 = k0[idx[:, 0]], k1[idx[:, 1]]
    inliers = fundamental_inliers(p0, p1, threshold)
    picture = draw_matches(
        read_image(image_dir / name0),
        read_image(image_dir / name1),
        p0,
        p1,
        inliers,
        max_matches,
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
    from ..h5io import read_features
    from ..images import read_image
    from ..viz import draw_keypoints, write_png

    setup_logging(quiet)
    keypoints = read_features(features, name).keypoints
    write_png(output, draw_keypoints(read_image(image_dir / name), keypoints))
    logger.info("%d keypoints; wrote %s", len(keypoints), output)
