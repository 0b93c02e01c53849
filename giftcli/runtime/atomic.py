"""How gift writes files: into folders made as needed, atomically (a reader, or a crash,
sees the old file or the new one, never half), through temporaries named by process id
so that those left by a killed process are removed by a later run.

The rule for every output of every command: missing folders on its path are created;
a path that cannot be a file's (a file where a folder should be, a folder that cannot
be written) is refused before any work starts.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from .errors import GiftError

_TEMPORARY = re.compile(r"\.tmp-(\d+)")


class OutputPathError(GiftError):
    """An output path whose folder cannot be made or written; the message names it."""


def prepare_output(path: Path) -> None:
    """Create the folders ``path`` goes in and check that a file can be written there.

    Raises:
        OutputPathError: a file stands where a folder is needed, or the folder cannot
            be made or written.
    """
    path = Path(path)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocking = next(p for p in (folder, *folder.parents) if p.exists() and not p.is_dir())
        raise OutputPathError(
            f"{path}: cannot make the folder {folder}: {blocking} is a file"
        ) from None
    except OSError as e:
        raise OutputPathError(f"{path}: cannot make the folder {folder} ({e.strerror})") from e
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"{path}: the folder {folder} is not writable")


def temporary_path(path: Path) -> Path:
    """Where this process builds ``path`` before moving it into place."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


def _process_gone(pid: int) -> bool:
    if pid == os.getpid():  # left by an earlier failed attempt of this process
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, someone else's
        return False
    return False


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove the temporaries of ``path`` (files or folders named ``<name>.tmp-<pid>``,
    with any suffix such as SQLite's ``-wal``) whose process is gone; returns them.

    A temporary of a process that still runs is another writer's work in progress and
    is left alone.
    """
    path = Path(path)
    removed = []
    for candidate in path.parent.iterdir():
        if not candidate.name.startswith(path.name):
            continue
        match = _TEMPORARY.match(candidate.name, len(path.name))
        if match is None or not _process_gone(int(match.group(1))):
            continue
        if candidate.is_dir() and not candidate.is_symlink():
            shutil.rmtree(candidate, ignore_errors=True)
        else:
            candidate.unlink(missing_ok=True)
        removed.append(candidate)
    return removed


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a synced temporary file and ``os.replace``.

    Raises:
        OutputPathError: see :func:`prepare_output`.
    """
    path = Path(path)
    prepare_output(path)
    tmp = temporary_path(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode())
