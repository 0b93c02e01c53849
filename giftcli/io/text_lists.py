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


def name_problem(name: str) -> str | None:
    """Why a list or pairs file (UTF-8 text, split on whitespace) cannot hold the image
    name, or None: empty, with whitespace, or not valid UTF-8 (a file name in another
    encoding, which Python keeps as surrogates)."""
    if not name:
        return "the name is empty"
    if any(c.isspace() for c in name):
        return (
            "the name has whitespace, which pairs files cannot hold (COLMAP and hloc split "
            "their lines on it); rename the file"
        )
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return "the name is not valid UTF-8 (features and pairs files need it); rename the file"
    return None
