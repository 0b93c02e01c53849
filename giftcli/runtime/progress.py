"""Progress bars on stderr that a ``--quiet`` switch turns off; each step is also where
a swallowed Ctrl-C surfaces (:mod:`giftcli.runtime.interrupts`)."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

import click

from .interrupts import raise_if_interrupted

T = TypeVar("T")


@contextlib.contextmanager
def progress_bar(items: Iterable[T], label: str, enabled: bool = True) -> Iterator[Iterable[T]]:
    """A click progress bar over ``items`` (or the bare iterable when disabled)."""
    if not enabled:
        yield _checked(items)
        return
    with click.progressbar(
        items, label=label, file=sys.stderr, show_pos=True, show_eta=True
    ) as bar:
        yield _checked(bar)


def _checked(items: Iterable[T]) -> Iterator[T]:
    for item in items:
        raise_if_interrupted()
        yield item
