"""Descriptor quality on our held-out validation wallpapers (``make bench``, after speed.py).

Builds the four synthetic splits (illum, view, es, and er over the full circle) from the images in
benchmarks/validation_images.txt (cached under results/validation/), runs PCK with DoG
keypoints (1024 per image) shared by every descriptor (default: every shipped descriptor,
the XFeat and SIFT peers included; ``--descriptors`` and ``--weights`` for others), prints
the markdown table and writes results/quality.{md,json}; then the rotation and scale
sweeps on the first --sweep-images listed images (results/sweep_{rotation,scale}.{csv,png}).
A descriptor without weights is reported as not run and the others go on. The posed
scenes are benchmarks/posed_scenes.py's.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import json
import time
from pathlib import Path

import click

from giftcli import __version__
from giftcli.cli.network_options import precision_option
from giftcli.cli.options import device_option, weights_option
from giftcli.cli.policy import fail, setup_logging
from giftcli.data.homography_pairs import load_pairs, write_synthetic_set
from giftcli.data.synthetic_views import SPLITS, SYNTHETIC_SIZE, crop_to_size
from giftcli.evaluation.pck import evaluate_pck
from giftcli.evaluation.sweeps import sweep_pck, write_sweep
from giftcli.features.descriptors import load_descriptors
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import ImageError, list_images, read_image
from giftcli.runtime.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
DESCRIPTORS = (
    "gift-xf-lite,gift-xf-fast,gift-xf,gift-xf-s,gift-dw,gift-s,gift,gift-r,vcnn,xfeat,sift"
)
MAX_KEYPOINTS = 1024


def build_validation_set(
    paths: list[Path], out: Path, pairs_per_image: int, seed: int, progress: bool
) -> list:
    """The four splits under ``out``, rebuilt only when their recipe changed."""
    recipe = {
        "images": [p.as_posix() for p in paths],
        "num_pairs": pairs_per_image * len(paths),
        "seed": seed,
        "size": list(SYNTHETIC_SIZE),
        "er_range": "paper",  # er over the full circle, as the paper (and our bars) state
        "gift_version": __version__,
    }
    recipe_path = out / "recipe.json"
    cached = recipe_path.is_file() and json.loads(recipe_path.read_text()) == recipe
    if not (cached and all((out / s).is_dir() for s in SPLITS)):
        for split in SPLITS:
            write_synthetic_set(
                paths,
                out,
                split,
                recipe["num_pairs"],
                seed,
                er_range=recipe["er_range"],
                overwrite=True,
                progress=progress,
            )
        atomic_write_text(recipe_path, json.dumps(recipe, indent=2) + "\n")
    return load_pairs(out)


@click.command()
@click.option(
    "--data",
    type=click.Path(file_okay=False, path_type=Path),
    default=ROOT / "data" / "wallpapers",
    show_default=True,
    help="the unpacked wallpaper packages (`make data`)",
)
@click.option(
    "--validation-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=ROOT / "benchmarks" / "validation_images.txt",
    show_default=True,
)
@click.option(
    "--results",
    type=click.Path(file_okay=False, path_type=Path),
    default=ROOT / "results",
    show_default=True,
)
@weights_option
@device_option
@precision_option
@click.option("--descriptors", default=DESCRIPTORS, show_default=True, help="comma-separated names")
@click.option("--pairs-per-image", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--sweep-images", type=click.IntRange(min=0), default=4, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("-q", "--quiet", is_flag=True, help="no progress bars")
def main(
    data: Path,
    validation_list: Path,
    results: Path,
    weights: Path | None,
    device: str,
    precision: str,
    descriptors: str,
    pairs_per_image: int,
    sweep_images: int,
    seed: int,
    quiet: bool,
) -> None:
    """PCK of every descriptor on the validation splits, and the sweeps."""
    setup_logging(quiet)
    start = time.perf_counter()
    try:
        if not data.is_dir():
            fail(f"{data}: not a directory; run `make data` to unpack the wallpapers")
        paths = [data / n for n in list_images(data, validation_list)]
        pairs = build_validation_set(
            paths, results / "validation", pairs_per_image, seed, not quiet
        )
        built = time.perf_counter()
        names = [n.strip() for n in descriptors.split(",") if n.strip()]
        descriptors, unavailable = load_descriptors(names, device, weights, precision)
        if not descriptors:
            fail("no descriptor could be loaded: " + "; ".join(unavailable.values()))
        detector = DoGDetector(max_keypoints=MAX_KEYPOINTS)
        report = evaluate_pck(pairs, detector, descriptors, progress=not quiet)
        report.unavailable.update(unavailable)
        report.config["validation_list"] = str(validation_list)
        scored = time.perf_counter()
        table = report.to_markdown()
        atomic_write_text(results / "quality.md", table)
        atomic_write_text(results / "quality.json", report.to_json())
        click.echo(f"\n## Quality: {len(pairs)} validation pairs ({results / 'quality.json'})\n")
        click.echo(table)
        click.echo("precision: " + ", ".join(f"{d.name} {d.precision}" for d in descriptors))
        images = [crop_to_size(read_image(p)) for p in paths[:sweep_images]]
        for kind in ("rotation", "scale") if images else ():
            sweep = sweep_pck(images, detector, descriptors, kind, progress=not quiet)
            csv_path, png_path = write_sweep(sweep, results)
            click.echo(f"## Sweep over {kind}: {len(images)} images ({png_path})\n")
            click.echo(sweep.to_markdown())
    except (ImageError, ValueError) as e:
        fail(str(e))
    end = time.perf_counter()
    click.echo(
        f"quality.py: {end - start:.0f} s (building/loading the set {built - start:.0f} s, "
        f"PCK {scored - built:.0f} s, sweeps {end - scored:.0f} s)"
    )


if __name__ == "__main__":
    main()
