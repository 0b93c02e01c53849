"""``gift pairs``."""

from __future__ import annotations

from pathlib import Path

import click

from .options import output_file, quiet_option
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
    """SOURCE is a folder of images, a features file, or a text list of image names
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
