"""``gift bench``: PCK on homography pair sets, synthetic pair sets, rotation/scale sweeps."""

from __future__ import annotations

from pathlib import Path

import click

from ..data.synthetic_views import ER_MAX_DEG, SPLITS
from ..evaluation.sweeps import SWEEPS
from ..features.presets import DEFAULT_SETTINGS
from ..model.registry import COMPARED
from .network_options import (
    descriptor_choice,
    descriptors_epilog,
    detector_option,
    precision_option,
)
from .options import device_option, output_dir_option, quiet_option, required, weights_option
from .policy import fail, logger, setup_logging


def _parse_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH such as 480x360, got {value!r}") from None
    if w < 16 or h < 16:
        raise click.BadParameter(f"{value}: each side must be at least 16 px")
    return w, h


def _parse_values(ctx: click.Context, param: click.Parameter, value: str | None):
    if value is None:
        return None
    try:
        values = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None
    if param.name == "scales" and min(values) <= 0:
        raise click.BadParameter("scale factors must be positive")
    return values


descriptor_option = click.option(
    "--descriptor",
    "descriptor_names",
    type=descriptor_choice,
    multiple=True,
    default=tuple(dict.fromkeys((DEFAULT_SETTINGS.descriptor, *COMPARED))),
    show_default=True,
    help="repeat to compare several at the same keypoints",
)
detector_options = [
    detector_option,
    click.option(
        "--max-keypoints",
        type=click.IntRange(min=1),
        default=1024,
        show_default=True,
        help="DoG: keep the strongest N per image",
    ),
    click.option(
        "--grid-step",
        type=click.IntRange(min=1),
        default=8,
        show_default=True,
        help="grid detector (dense mode) spacing in px",
    ),
]


def _apply(options):
    """Decorate a command with a list of click options, in order."""

    def decorate(f):
        for option in reversed(options):
            f = option(f)
        return f

    return decorate


@click.group()
def bench() -> None:
    """`bench pck` scores descriptors on pair sets with ground-truth homographies,
    `bench make-synthetic` makes such sets, `bench sweep` plots PCK against rotation and
    scale. Real photographs: `make bench STRECHA=PATH` (docs/evaluation.md)."""


@bench.command("pck", epilog=descriptors_epilog)
@click.argument("data", type=click.Path(file_okay=False, path_type=Path))
@descriptor_option
@_apply(detector_options)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=480,
    show_default=True,
    help="downscale images to this longer side, H adjusted (0: full size)",
)
@weights_option
@device_option
@precision_option
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="also write the summary and per-pair records as JSON",
)
@quiet_option
def pck(
    data: Path,
    descriptor_names: tuple[str, ...],
    detector: str,
    max_keypoints: int,
    grid_step: int,
    resize_max: int,
    weights: Path | None,
    device: str,
    precision: str,
    json_path: Path | None,
    quiet: bool,
) -> None:
    """PCK@1/2/5 of each descriptor on the pairs in DATA, printed as a markdown table.

    DATA is an HPatches folder (i_*/v_* sequences of 1.ppm..6.ppm and H_1_k) or any
    folder of pair folders holding 1.png 2.png H_1_2 (e.g. `gift bench make-synthetic`
    output). Keypoints are detected once per image and shared by all descriptors.
    """
    from ..data.homography_pairs import load_pairs
    from ..evaluation.pck import evaluate_pck
    from ..features.descriptors import load_descriptors
    from ..features.detectors import make_detector
    from ..runtime.atomic import atomic_write_text

    setup_logging(quiet)
    pairs = load_pairs(data)
    det = make_detector(detector, max_keypoints=max_keypoints, grid_step=grid_step)
    descriptors, unavailable = load_descriptors(list(descriptor_names), device, weights, precision)
    if not descriptors:
        fail("no descriptor could be loaded: " + "; ".join(unavailable.values()))
    logger.info("%d pairs in %s", len(pairs), data)
    report = evaluate_pck(pairs, det, descriptors, progress=not quiet, max_side=resize_max)
    report.unavailable.update(unavailable)
    if json_path is not None:
        atomic_write_text(json_path, report.to_json())
        logger.info("wrote %s", json_path)
    click.echo(report.to_markdown(), nl=False)


@bench.command("make-synthetic")
@click.argument("image_dir", type=click.Path(file_okay=False, path_type=Path))
@output_dir_option("set root; each split goes to OUTPUT_DIR/<split>/NNNN/{1.png,2.png,H_1_2}")
@click.option(
    "--split",
    "splits",
    type=click.Choice(SPLITS),
    multiple=True,
    default=SPLITS,
    show_default=True,
    help="illum: lighting; view: viewpoint; es: zoom by 2.8-4x; er: in-plane rotation "
    "(repeat for several)",
)
@click.option(
    "--num-pairs",
    type=click.IntRange(min=1),
    default=100,
    show_default=True,
    help="pairs per split (from images)",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="seed of the random homographies"
)
@click.option(
    "--er-range",
    type=click.Choice(sorted(ER_MAX_DEG)),
    default="code",
    show_default=True,
    help="ER rotations: U(-90, 90) deg as the authors' code, or U(-180, 180) as the paper",
)
@click.option(
    "--size",
    default="480x360",
    show_default=True,
    callback=_parse_size,
    help="WxH of the images made from IMAGE_DIR",
)
@click.option(
    "--image-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="use only these images (names relative to IMAGE_DIR, one per line)",
)
@click.option(
    "--from-pairs",
    is_flag=True,
    help="IMAGE_DIR is a pair set (e.g. HPatches): make one variant of each pair by "
    "transforming its second image, as the authors made ES/ER-HPatches",
)
@click.option(
    "--resize-max",
    type=click.IntRange(min=0),
    default=480,
    show_default=True,
    help="--from-pairs: downscale the pairs to this longer side first (0: full size)",
)
@click.option("--overwrite", is_flag=True, help="replace splits that already exist")
@quiet_option
def make_synthetic(
    image_dir: Path,
    output_dir: Path | None,
    splits: tuple[str, ...],
    num_pairs: int,
    seed: int,
    er_range: str,
    size: tuple[int, int],
    image_list: Path | None,
    from_pairs: bool,
    resize_max: int,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Build seeded illum / view / es / er pair sets from the images in IMAGE_DIR."""
    from ..data.homography_pairs import load_pairs, write_pair_variants, write_synthetic_set
    from ..io.images import list_images

    setup_logging(quiet)
    required(output_dir, "--output-dir")
    if from_pairs:
        base = load_pairs(image_dir)
    else:
        paths = [image_dir / n for n in list_images(image_dir, image_list)]
        if not paths:
            fail(f"{image_dir}: no images found (looked for jpg, png, ppm, ...)")
    for split in dict.fromkeys(splits):
        if from_pairs:
            written = write_pair_variants(
                base,
                output_dir,
                split,
                seed,
                max_side=resize_max,
                er_range=er_range,
                overwrite=overwrite,
                progress=not quiet,
            )
        else:
            written = write_synthetic_set(
                paths,
                output_dir,
                split,
                num_pairs,
                seed,
                size=size,
                er_range=er_range,
                overwrite=overwrite,
                progress=not quiet,
            )
        logger.info("wrote %d %s pairs to %s", len(written), split, output_dir / split)


@bench.command("sweep", epilog=descriptors_epilog)
@click.argument("image_dir", type=click.Path(file_okay=False, path_type=Path))
@output_dir_option("folder for sweep_<kind>.csv and sweep_<kind>.png")
@click.option(
    "--kind",
    "kinds",
    type=click.Choice(sorted(SWEEPS)),
    multiple=True,
    default=tuple(SWEEPS),
    show_default=True,
    help="which sweep (repeat for both): in-plane rotation or zoom",
)
@descriptor_option
@_apply(detector_options)
@click.option(
    "--num-images",
    type=click.IntRange(min=1),
    default=4,
    show_default=True,
    help="use the first N images (centre-cropped to 480x360)",
)
@click.option(
    "--image-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="use these images (names relative to IMAGE_DIR, one per line)",
)
@click.option(
    "--rotations",
    callback=_parse_values,
    help="comma-separated angles in deg [default: 0,30,...,180]",
)
@click.option(
    "--scales",
    callback=_parse_values,
    help="comma-separated zoom factors [default: 1,1.5,...,4]",
)
@weights_option
@device_option
@precision_option
@quiet_option
def sweep(
    image_dir: Path,
    output_dir: Path | None,
    kinds: tuple[str, ...],
    descriptor_names: tuple[str, ...],
    detector: str,
    max_keypoints: int,
    grid_step: int,
    num_images: int,
    image_list: Path | None,
    rotations: tuple[float, ...] | None,
    scales: tuple[float, ...] | None,
    weights: Path | None,
    device: str,
    precision: str,
    quiet: bool,
) -> None:
    """PCK as rotation (0-180 deg) and scale (1x-4x) grow, as CSV, PNG plot and table."""
    from ..data.synthetic_views import crop_to_size
    from ..evaluation.sweeps import sweep_pck, write_sweep
    from ..features.descriptors import load_descriptors
    from ..features.detectors import make_detector
    from ..io.images import list_images, read_image

    setup_logging(quiet)
    required(output_dir, "--output-dir")
    names = list_images(image_dir, image_list)[:num_images]
    if not names:
        fail(f"{image_dir}: no images found (looked for jpg, png, ppm, ...)")
    images = [crop_to_size(read_image(image_dir / n)) for n in names]
    det = make_detector(detector, max_keypoints=max_keypoints, grid_step=grid_step)
    descriptors, unavailable = load_descriptors(list(descriptor_names), device, weights, precision)
    if not descriptors:
        fail("no descriptor could be loaded: " + "; ".join(unavailable.values()))
    for kind in dict.fromkeys(kinds):
        values = {"rotation": rotations, "scale": scales}[kind]
        result = sweep_pck(images, det, descriptors, kind, values, progress=not quiet)
        csv_path, png_path = write_sweep(result, output_dir)
        logger.info("wrote %s and %s", csv_path, png_path)
        click.echo(result.to_markdown())
