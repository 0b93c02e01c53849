"""The ``gift`` command line: click parsing only, over the public ``giftcli`` API.

Each command group lives in its own module and is registered here.
"""

from __future__ import annotations

import click

from .. import __program__, __version__
from .bench import bench
from .colmap import import_colmap, reconstruct
from .extract import extract
from .match import match, pairs
from .policy import DEBUG_ENV, GiftGroup
from .pose_eval import pose_eval
from .train import train
from .viz import viz


@click.group(cls=GiftGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name=__program__)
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
    cli(prog_name=__program__)
