"""What every command shares: one-line log messages on stderr and one-line failures."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import NoReturn

import click

logger = logging.getLogger("giftcli")


class _OneLineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno == logging.INFO else f"{record.levelname.lower()}: "
        return f"gift: {level}{record.getMessage()}"


def setup_logging(quiet: bool) -> None:
    """Send the package logger to stderr; ``quiet`` keeps warnings and errors only."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_OneLineFormatter())
    logger.handlers[:] = [handler]
    logger.setLevel(logging.WARNING if quiet else logging.INFO)
    logger.propagate = False


def fail(message: str) -> NoReturn:
    """Stop the command with a one-line error and exit status 1."""
    raise click.ClickException(message)


quiet_option = click.option("-q", "--quiet", is_flag=True, help="no progress bar, warnings only")
device_option = click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True
)
precision_option = click.option(
    "--precision",
    type=click.Choice(["auto", "fp32", "bf16"]),
    default="auto",
    show_default=True,
    help="network compute precision; auto: bf16 where the CPU (AMX-BF16, AVX-512 BF16) or "
    "GPU runs it natively, else fp32. Descriptors are float32 either way",
)
colmap_schema_option = click.option(
    "--colmap-schema",
    type=click.Choice(["3", "4"]),
    callback=lambda _ctx, _param, value: None if value is None else int(value),
    help="COLMAP database tables: 3 = COLMAP 3.x's, read by COLMAP 3.x (what distributions "
    "ship) and by pycolmap 4.x; 4 = pycolmap 4.x's (rigs, frames), which COLMAP 3.x cannot "
    "open. Default: 3 for a new database; an existing one keeps its own",
)


def load_descriptors(
    names: list[str], device: str, weights: Path | None, precision: str = "auto"
) -> tuple[list, dict[str, str]]:
    """Build the named descriptors; those whose weights cannot be loaded are set aside.

    Returns:
        ``(descriptors, unavailable)`` with ``unavailable`` mapping a name to the
        one-line reason (logged as a warning), so that a benchmark goes on without it.

    Raises:
        ValueError: an unknown name or device.
    """
    from ..descriptors import make_descriptor
    from ..devices import resolve_device
    from ..weights import WeightsError

    resolved = resolve_device(device)
    descriptors, unavailable = [], {}
    for name in dict.fromkeys(names):
        try:
            descriptors.append(make_descriptor(name, resolved, weights, precision))
        except WeightsError as e:
            unavailable[name] = str(e)
            logger.warning("%s: not evaluated: %s", name, e)
    return descriptors, unavailable
