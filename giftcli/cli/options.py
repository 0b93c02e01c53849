"""The options several commands share; every list of choices is read from its registry."""

from __future__ import annotations

from pathlib import Path

import click

from ..features.detectors import DETECTORS
from ..features.presets import DEFAULT_SETTINGS
from ..io.colmap.schema import SCHEMAS
from ..model.precision import PRECISIONS
from ..model.registry import DESCRIPTORS, REGISTRY
from ..runtime.devices import DEVICE_CHOICES

existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
existing_dir = click.Path(exists=True, file_okay=False, path_type=Path)
output_file = click.Path(dir_okay=False, path_type=Path)
output_dir = click.Path(file_okay=False, path_type=Path)

quiet_option = click.option("-q", "--quiet", is_flag=True, help="no progress bar, warnings only")
overwrite_option = click.option("--overwrite", is_flag=True, help="replace existing output")
device_option = click.option(
    "--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True
)
precision_option = click.option(
    "--precision",
    type=click.Choice(PRECISIONS),
    default="auto",
    show_default=True,
    help="network compute precision; auto: bf16 where the CPU (AMX-BF16, AVX-512 BF16) or "
    "GPU runs it natively, else fp32. Descriptors are float32 either way",
)
weights_option = click.option(
    "--weights",
    type=existing_dir,
    help="weights folder with a manifest.json (default: the shipped weights)",
)
colmap_schema_option = click.option(
    "--colmap-schema",
    type=click.Choice([str(s) for s in SCHEMAS]),
    callback=lambda _ctx, _param, value: None if value is None else int(value),
    help="COLMAP database tables: 3 = COLMAP 3.x's, read by COLMAP 3.x (what distributions "
    "ship) and by pycolmap 4.x; 4 = pycolmap 4.x's (rigs, frames), which COLMAP 3.x cannot "
    "open. Default: 3 for a new database; an existing one keeps its own",
)
descriptor_choice = click.Choice(DESCRIPTORS)
descriptors_epilog = "\b\nDescriptors (--descriptor):\n" + "\n".join(
    f"  {name:<10} {spec.summary}" for name, spec in REGISTRY.items()
)
"""The one-line description of every descriptor, for the help of the commands that take one."""
detector_option = click.option(
    "--detector",
    type=click.Choice(sorted(DETECTORS)),
    default=DEFAULT_SETTINGS.detector,
    show_default=True,
)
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


def colmap_logging(quiet: bool) -> None:
    """Quiet COLMAP's INFO lines (noise here); ``quiet`` keeps its errors only."""
    import pycolmap

    pycolmap.logging.minloglevel = 2 if quiet else 1


def _parse_cluster(_ctx, _param, value: str | None):
    from ..cluster.engine import ClusterSpec

    try:
        return None if value is None else ClusterSpec.parse(value)
    except ValueError as e:
        raise click.BadParameter(str(e)) from e


cluster_option = click.option(
    "--cluster",
    metavar="local:N|tcp://HOST:PORT",
    callback=_parse_cluster,
    help="run on a Dask cluster: N local worker processes, or the scheduler at that "
    "address (needs gift[cluster]; see docs/usage.md, Large collections)",
)
shard_size_option = click.option(
    "--shard-size",
    type=click.IntRange(min=1),
    help="with --cluster: images (extract, default 16) or pairs (match, default 500) per task",
)
