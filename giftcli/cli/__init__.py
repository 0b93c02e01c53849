"""The ``gift`` command line: click parsing only, over the typed ``giftcli`` API.

Each area's commands live in their own module and are registered here.
"""

from __future__ import annotations

import click

from .. import __version__
from ..runtime.cpu_defaults import apply_cpu_runtime_defaults
from .bench import bench
from .common import DEBUG_ENV, GiftGroup
from .extract import extract
from .pipeline import import_colmap, match, pairs, pose_eval, reconstruct, viz
from .train import train


@click.group(cls=GiftGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gift")
@click.option(
    "--debug",
    is_flag=True,
    envvar=DEBUG_ENV,
    help=f"show the traceback of a failure too (also: {DEBUG_ENV}=1)",
)
def cli(debug: bool) -> None:
    """GIFT local features: extract, match, import into COLMAP, evaluate, train."""


cli.add_command(extract)
cli.add_command(bench)
cli.add_command(pairs)
cli.add_command(match)
cli.add_command(import_colmap)
cli.add_command(reconstruct)
cli.add_command(pose_eval)
cli.add_command(viz)
cli.add_command(train)


def main() -> None:
    """Console-script entry point."""
    # read when torch loads: the commands import it lazily
    apply_cpu_runtime_defaults()
    cli(prog_name="gift")
