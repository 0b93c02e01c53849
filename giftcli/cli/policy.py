"""What every command shares: one-line log messages on stderr and one error policy.

The policy, applied once for all commands by :class:`GiftGroup`:

- a failure the user can act on (:class:`giftcli.runtime.errors.GiftError`, or the system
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
from typing import NoReturn

import click

from ..runtime.errors import GiftError
from ..runtime.interrupts import sticky_interrupts

logger = logging.getLogger("giftcli")

DEBUG_ENV = "GIFT_DEBUG"

ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}
"""System errors that say something about the machine (disk full, read-only, not
allowed), not about gift: shown as one-line failures."""


INTERRUPTED = (
    "interrupted; what was finished is kept (see above), "
    "and rerunning the same command resumes from there"
)


class Interrupted(click.ClickException):
    """Ctrl-C: exit status 130, the shell's convention for SIGINT."""

    exit_code = 130


class GiftGroup(click.Group):
    """The ``gift`` command group: runs a command under the error policy (module doc)."""

    def invoke(self, ctx: click.Context):
        debug = ctx.params.get("debug", False)
        try:
            with sticky_interrupts():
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
            raise Interrupted(INTERRUPTED) from None
        except SystemError as e:
            # Ctrl-C that lands inside a C extension's call (e.g. numpy reading a file)
            # comes out as "returned a result with an exception set", chained to it.
            if not isinstance(e.__cause__ or e.__context__, KeyboardInterrupt):
                raise
            raise Interrupted(INTERRUPTED) from None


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
