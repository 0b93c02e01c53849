"""The ``gift`` command line: click parsing only, over the public ``giftcli`` API.

Each command lives in its own module, imported only when that command runs: ``gift
--help`` and the commands that run no network start without torch.
"""

from __future__ import annotations

import importlib

import click

from .. import __program__, __version__
from .policy import DEBUG_ENV, GiftGroup

COMMANDS: dict[str, tuple[str, str]] = {
    "extract": (
        "extract",
        "Detect and describe keypoints: features file or database.",
    ),
    "pairs": ("pairs", "Choose image pairs: exhaustive, sequential or by retrieval."),
    "match": ("match", "Match features over image pairs (mutual nearest neighbours)."),
    "import-colmap": (
        "colmap",
        "Write features and matches into a COLMAP database, verified.",
    ),
    "reconstruct": (
        "colmap",
        "Incremental mapping (COLMAP) on a database -> model folder.",
    ),
    "info": ("info", "What a features file, matches file or COLMAP database holds."),
    "viz": ("viz", "Pictures of matches and keypoints (PNG)."),
    "pose-eval": ("pose_eval", "Relative-pose errors of matched features on posed images."),
    "bench": ("bench", "Evaluate descriptors on homography pair sets and sweeps."),
    "train": ("train", "Train a descriptor on a folder of images."),
}
"""Every command: the module under ``giftcli.cli`` that defines it, and its one-line summary
(what ``gift --help`` lists, and the first line of the command's own help)."""


class LazyGiftGroup(GiftGroup):
    """The ``gift`` group whose commands are imported on first use (:data:`COMMANDS`)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, summary = COMMANDS[name]
        command = getattr(importlib.import_module(f"{__name__}.{module}"), name.replace("-", "_"))
        command.short_help = summary
        if not (command.help or "").startswith(summary):
            command.help = summary + ("\n\n" + command.help if command.help else "")
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, summary) for name, (_, summary) in COMMANDS.items()])


@click.group(cls=LazyGiftGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name=__program__)
@click.option(
    "--debug",
    is_flag=True,
    envvar=DEBUG_ENV,
    help=f"show the traceback of a failure too (also: {DEBUG_ENV}=1)",
)
def cli(debug: bool) -> None:
    """GIFT local features for COLMAP and hloc: extract, match, reconstruct, evaluate.

    \b
    The pipeline, with the default descriptor (gift-xf-lite):
      gift extract IMAGES -o features.h5
      gift pairs features.h5 -o pairs.txt
      gift match features.h5 --pairs pairs.txt -o matches.h5
      gift import-colmap features.h5 matches.h5 --database db.db --image-dir IMAGES
      gift reconstruct --database db.db --image-dir IMAGES --output-dir model/
    """


def main() -> None:
    """Console-script entry point."""
    cli(prog_name=__program__)
