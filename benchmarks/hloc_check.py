"""gift's files read by hloc itself: hloc's NN-mutual matching and ``reconstruction.main``
on a gift features file, against gift's own pipeline on the same file.

hloc is not on PyPI: point ``PYTHONPATH`` at a checkout of cvg/Hierarchical-Localization
(its ``hloc`` package; no install needed). For each features file given (one image folder
each), hloc matches every pair with its ``NN-mutual`` configuration and maps them; the
number of registered images is printed beside gift's own (``gift pairs``, ``match``,
``import-colmap``, ``reconstruct`` with their defaults). Writes into ``--results``.

    PYTHONPATH=PATH/TO/Hierarchical-Localization .venv/bin/python benchmarks/hloc_check.py \\
        --results results/hloc FEATURES.h5:IMAGE_DIR ...
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

from pathlib import Path

import click

import giftcli
from giftcli.cli.options import colmap_logging
from giftcli.cli.policy import fail, setup_logging
from giftcli.io.features_file import H5FeatureSource


@click.command()
@click.argument("inputs", nargs=-1, required=True)
@click.option("--results", type=click.Path(file_okay=False, path_type=Path), required=True)
def main(inputs: tuple[str, ...], results: Path) -> None:
    """Registered images, hloc's pipeline beside gift's, for each FEATURES:IMAGE_DIR."""
    setup_logging(True)
    colmap_logging(True)
    try:
        from hloc import match_features, pairs_from_exhaustive, reconstruction
    except ImportError as e:
        fail(f"hloc is not importable ({e}); put a checkout of it on PYTHONPATH")
    click.echo(
        "| features | images | hloc: registered / 3D points | gift: registered / 3D points |"
    )
    click.echo("|---|---:|---:|---:|")
    for item in inputs:
        features, image_dir = (Path(p) for p in item.split(":", 1))
        out = results / features.parent.name
        out.mkdir(parents=True, exist_ok=True)
        names = H5FeatureSource(features).names()
        pairs = out / "pairs.txt"
        pairs_from_exhaustive.main(pairs, image_list=names)
        matches = out / "hloc-matches.h5"
        match_features.main(
            match_features.confs["NN-mutual"], pairs, features=features, matches=matches
        )
        theirs = reconstruction.main(out / "hloc-sfm", image_dir, pairs, features, matches)
        giftcli.match(features, out / "gift-matches.h5", pairs=pairs, overwrite=True)
        giftcli.import_colmap(
            features, out / "gift-matches.h5", out / "gift.db", image_dir, overwrite=True
        )
        ours = giftcli.reconstruct(out / "gift.db", image_dir, out / "gift-model", overwrite=True)
        click.echo(
            f"| {features} | {len(names)} | {theirs.num_reg_images()} / {theirs.num_points3D()} "
            f"| {ours.num_registered} / {ours.num_points3D} |"
        )


if __name__ == "__main__":
    main()
