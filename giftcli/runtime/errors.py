"""The base class of every failure a user can act on, and how its messages list names."""

from __future__ import annotations


class GiftError(Exception):
    """Bad input, an output that cannot be written, not enough memory: something the user
    can fix. The message names the file (or option) and says what is wrong; the command
    line prints it as one ``Error: ...`` line. Other exceptions are bugs and keep their
    traceback.
    """


def listing(items: list[str], limit: int = 10) -> str:
    """``a, b, c (and 7 more)``: the first ``limit`` items of a message's list."""
    more = f" (and {len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more
