"""The ``gift`` command line: click parsing only, over the typed ``giftcli`` API.

Each area's commands live in their own module and are registered here.
"""

from __future__ import annotations

import os

import click

from .. import __version__
from .bench import bench
from .extract import extract
from .pipeline import import_colmap, match, pairs, pose_eval, reconstruct, viz
from .train import train


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gift")
def cli() -> None:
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
    # CPU runtime defaults, read when torch loads (the commands import it lazily): huge
    # pages for big tensors (page faults cost the CNN ~20%), and OpenMP workers that
    # sleep instead of spinning (spinning on a busy 2-core machine is ~10x slower).
    # An explicit environment wins. See docs/performance.md.
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cli(prog_name="gift")
