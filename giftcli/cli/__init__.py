"""The ``gift`` command line: click parsing only, over the typed ``giftcli`` API.

Each area's commands live in their own module and are registered here.
"""

from __future__ import annotations

import click

from .. import __version__
from .extract import extract
from .train import train


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gift")
def cli() -> None:
    """GIFT local features: extract, match, import into COLMAP, evaluate, train."""


cli.add_command(extract)
cli.add_command(train)


def main() -> None:
    """Console-script entry point."""
    cli(prog_name="gift")
