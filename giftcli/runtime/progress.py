"""Progress bars on stderr that a ``--quiet`` switch turns off."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

import click

T = TypeVar("T")


@contextlib.contextmanager
def progress_bar(items: Iterable[T], label: str, enabled: bool = True) -> Iterator[Iterable[T]]:
    """A click progress bar over ``items`` (or the bare iterable when disabled)."""
    if not enabled:
        yield items
        return
    with click.progressbar(
        items, label=label, file=sys.stderr, show_pos=True, show_eta=True
    ) as bar:
        yield bar
