"""What every command shares: one-line log messages on stderr and one error policy.

The policy, applied once for all commands by :class:`GiftGroup`:

- a failure the user can act on (:class:`giftcli.errors.GiftError`, or the system
  refusing a write: no space, read-only, permission) prints one line
  ``Error: <path>: <what is wrong>`` and exits with status 1;
- a usage mistake (options that do not fit together) exits with status 2;
- Ctrl-C exits with status 130 after the outputs have said what they kept;
- anything else is a bug and keeps its traceback. ``gift --debug`` (or
  ``GIFT_DEBUG=1``) shows the traceback of the first kind too.
"""

from __future__ import annotations

import errno
import logging
import sys
from pathlib import Path
from typing import NoReturn

import click

from ..errors import GiftError

logger = logging.getLogger("giftcli")

DEBUG_ENV = "GIFT_DEBUG"

ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}
"""System errors that say something about the machine (disk full, read-only, not
allowed), not about gift: shown as one-line failures."""


class Interrupted(click.ClickException):
    """Ctrl-C: exit status 130, the shell's convention for SIGINT."""

    exit_code = 130


class GiftGroup(click.Group):
    """The ``gift`` command group: runs a command under the error policy (module doc)."""

    def invoke(self, ctx: click.Context):
        debug = ctx.params.get("debug", False)
        try:
            return super().invoke(ctx)
        except GiftError as e:
            if debug:
                raise
            raise click.ClickException(str(e)) from e
        except OSError as e:
            if debug or e.errno not in ENVIRONMENT_ERRNOS:
                raise
            where = f"{e.filename}: " if e.filename else ""
            raise click.ClickException(f"{where}{e.strerror}") from e
        except KeyboardInterrupt:
            raise Interrupted(
                "interrupted; what was finished is kept (see above), "
                "and rerunning the same command resumes from there"
            ) from None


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


def usage_error(message: str) -> NoReturn:
    """Stop the command for options that do not fit together (exit status 2)."""
    raise click.UsageError(message)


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


def load_descriptors(
    names: list[str], device: str, weights: Path | None, precision: str = "auto"
) -> tuple[list, dict[str, str]]:
    """Build the named descriptors; those whose weights cannot be loaded are set aside.

    Returns:
        ``(descriptors, unavailable)`` with ``unavailable`` mapping a name to the
        one-line reason (logged as a warning), so that a benchmark goes on without it.

    Raises:
        ValueError: an unknown name.
        DeviceError: a device that is not there.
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
