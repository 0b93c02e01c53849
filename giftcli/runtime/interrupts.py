"""Ctrl-C that is never lost.

Python's own SIGINT handler raises :class:`KeyboardInterrupt` in whatever code runs at
that moment; when that is a finaliser or a weakref callback, the interpreter prints
"Exception ignored" and the command goes on as if nothing happened. Inside
:func:`sticky_interrupts` a Ctrl-C is also remembered, and :func:`raise_if_interrupted`
(called by every progress loop) raises it again at the next item.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

_pending = False


def _on_sigint(signum: int, frame: object) -> None:
    global _pending
    _pending = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def sticky_interrupts() -> Iterator[None]:
    """Remember every Ctrl-C inside the block.

    A no-op outside the main thread, and where SIGINT does not raise
    :class:`KeyboardInterrupt` to begin with (ignored, as in a background job of a
    non-interactive shell, or handled by the caller).
    """
    global _pending
    main = threading.current_thread() is threading.main_thread()
    if not main or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    previous = signal.signal(signal.SIGINT, _on_sigint)
    _pending = False
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _pending = False


def raise_if_interrupted() -> None:
    """Raise :class:`KeyboardInterrupt` if a Ctrl-C came and was swallowed on its way."""
    global _pending
    if _pending:
        _pending = False
        raise KeyboardInterrupt
