"""The base class of every failure a user can act on."""

from __future__ import annotations


class GiftError(Exception):
    """Bad input, an output that cannot be written, not enough memory: something the user
    can fix. The message names the file (or option) and says what is wrong; the command
    line prints it as one ``Error: ...`` line. Other exceptions are bugs and keep their
    traceback.
    """
