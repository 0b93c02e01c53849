"""``gift info``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .options import existing_file


@click.command()
@click.argument("file", type=existing_file)
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON, for scripts")
def info(file: Path, as_json: bool) -> None:
    """FILE is a features file, a matches file or a COLMAP database: its descriptor and
    settings (provenance), its images, and keypoints and matches per image and per pair
    (min, median, max)."""
    from ..io.file_summary import format_summary, summarize

    summary = summarize(file)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
