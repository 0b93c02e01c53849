"""Text files with one entry per line (image lists, pairs files), read one way.

UTF-8 text; blank lines and ``#`` comment lines are skipped. An image name in such a
file cannot hold whitespace: COLMAP and hloc split pairs-file lines on it.
"""

from __future__ import annotations

from pathlib import Path

from ..runtime.errors import GiftError


def read_lines(path: Path, what: str, error: type[GiftError]) -> list[tuple[int, str]]:
    """``(line number, stripped line)`` of every entry of a list file.

    Args:
        what: what the file should be, for the message (``"pairs file"``).
        error: the exception to raise, the caller's kind of input error.

    Raises:
        error: the file is not UTF-8 text.
    """
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError:
        raise error(f"{path}: not a text {what} (not UTF-8)") from None
    lines = (line.strip() for line in text.splitlines())
    return [(n, line) for n, line in enumerate(lines, start=1) if line and line[0] != "#"]


def valid_name(name: str) -> bool:
    """Whether a list or pairs file can hold the image name (not empty, no whitespace)."""
    return bool(name) and not any(c.isspace() for c in name)
