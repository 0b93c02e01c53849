"""The options several commands share, and the one vocabulary they are spelled in.

- ``-o/--output`` is always a file; a folder is ``--output-dir``.
- The COLMAP database is ``--database`` wherever one is read or written; a command that
  creates one takes the camera options (``--camera-model``, ``--single-camera``,
  ``--intrinsics``) with it.
- A pixel threshold is named by what it bounds: ``--verify-max-error`` (geometric
  verification), ``--pose-max-error`` (relative-pose RANSAC).

Old spellings stay as hidden aliases for a release (:func:`renamed`). Nothing here imports
torch: the commands that run no network start without it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import click

from ..io.colmap.cameras import CAMERA_MODELS, DEFAULT_CAMERA_MODEL
from ..io.colmap.schema import SCHEMAS
from ..runtime.devices import DEVICE_CHOICES

existing_file = click.Path(exists=True, dir_okay=False, path_type=Path)
existing_dir = click.Path(exists=True, file_okay=False, path_type=Path)
output_file = click.Path(dir_okay=False, path_type=Path)
output_dir = click.Path(file_okay=False, path_type=Path)


def renamed(old: str, new: str, **attrs: object) -> Callable:
    """Keep ``old`` (e.g. ``--colmap-db``) as a hidden spelling of the option ``new``
    (e.g. ``--database``) for a release: given, it prints a deprecation line and sets
    ``new``'s value. ``attrs`` are the option's (``type``, ``is_flag``...)."""
    dest = "renamed_" + new.lstrip("-").replace("-", "_")
    param = new.lstrip("-").replace("-", "_")

    def decorate(command: Callable) -> Callable:
        @functools.wraps(command)
        def run(*args: object, **kwargs: object) -> object:
            value = kwargs.pop(dest)
            if value is not None and value is not False:
                source = click.get_current_context().get_parameter_source(param)
                if source not in (None, click.core.ParameterSource.DEFAULT):
                    raise click.UsageError(f"{old} is the old name of {new}: give one of them")
                click.echo(f"gift: warning: {old} is now {new}; the old name goes", err=True)
                kwargs[param] = value
            return command(*args, **kwargs)

        return click.option(*old.split("/"), dest, hidden=True, **attrs)(run)

    return decorate


def required(value: object, option: str) -> None:
    """Refuse a missing option that a renamed spelling could have given."""
    if value is None:
        raise click.UsageError(f"Missing option '{option}'.")


quiet_option = click.option("-q", "--quiet", is_flag=True, help="no progress bar, warnings only")
overwrite_option = click.option("--overwrite", is_flag=True, help="replace existing output")
device_option = click.option(
    "--device",
    type=click.Choice(DEVICE_CHOICES),
    default="auto",
    show_default=True,
    help="where networks and matching run; auto: the GPU when torch sees one, else the CPU",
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


def database_option(help: str) -> Callable:
    """``--database``, with ``--colmap-db`` as its old spelling."""

    def decorate(command: Callable) -> Callable:
        command = renamed("--colmap-db", "--database", type=output_file)(command)
        return click.option("--database", type=output_file, help=help)(command)

    return decorate


def camera_options(command: Callable) -> Callable:
    """The options that say how a new database's cameras are made."""
    for option in reversed(
        (
            click.option(
                "--camera-model",
                type=click.Choice(CAMERA_MODELS),
                default=DEFAULT_CAMERA_MODEL,
                show_default=True,
                help="COLMAP model of a camera made from an image's size and EXIF focal length",
            ),
            click.option("--single-camera", is_flag=True, help="one camera shared by all images"),
            click.option(
                "--intrinsics",
                type=existing_file,
                help="known cameras, lines 'NAME MODEL WIDTH HEIGHT PARAMS...' (hloc's format)",
            ),
        )
    ):
        command = option(command)
    return command


def output_dir_option(help: str) -> Callable:
    """``--output-dir`` (required: the command checks it, :func:`required`), with
    ``-o/--output`` as its old spelling."""

    def decorate(command: Callable) -> Callable:
        command = renamed("-o/--output", "--output-dir", type=output_dir)(command)
        return click.option("--output-dir", type=output_dir, help=f"{help}  [required]")(command)

    return decorate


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
    help="geometric verification: the largest epipolar error (px) of an inlier (COLMAP's "
    "RANSAC threshold)",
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
