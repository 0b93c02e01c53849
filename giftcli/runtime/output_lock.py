"""One writer per output: an exclusive lock held while a run writes a file.

The lock is ``flock`` on ``<output>.lock`` beside the output, which holds the owner's
process id. The kernel drops it when the owner exits, killed or not, so a lock is never
stale; the file itself is removed when the lock is released (one left by a killed
process is reused and then removed by the next run).
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

from .errors import GiftError


class OutputBusyError(GiftError):
    """Another writer holds the output; the message names it by process id."""


class OutputLock:
    """Hold the exclusive lock on ``path``: acquired at once, or :class:`OutputBusyError`.

    Released by :meth:`release`, on leaving a ``with`` block, or when the object is
    garbage-collected (a writer dropped without closing, as a killed process's).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._fd: int | None = None
        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = _read_owner(fd)
                os.close(fd)
                who = "this process" if owner == str(os.getpid()) else "another gift process"
                raise OutputBusyError(
                    f"{self.path}: {who} (pid {owner}) is writing it; "
                    "wait for it to finish, or write to another file"
                ) from None
            if _same_file(fd, self.lock_path):
                break
            os.close(fd)  # a releasing owner removed that file: lock the new one
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        """Remove the lock file and release the lock (a second call does nothing)."""
        if self._fd is None:
            return
        self.lock_path.unlink(missing_ok=True)  # while still holding it: see _same_file
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # the lock goes, the file stays: as after a kill


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


def _read_owner(fd: int) -> str:
    """The owner's pid from the lock file; it writes it just after locking, so wait a bit."""
    for _ in range(20):
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if text.isdigit():
            return text
        time.sleep(0.01)
    return "unknown"
