"""Shards: a run's images (or pairs) cut into pieces, and the folder of their files.

A shard is named by a digest of the items it was planned with, so that a rerun of the
same plan finds the files of the shards an earlier run finished. Each shard has, in
``<output>.shards/``: ``<id>.h5`` (its features or matches, in the output's layout),
``<id>.txt`` (its image list, for extraction) and ``<id>.json``, written last: the
shard's record (the images that failed, with why). A shard is finished
when its record exists.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..runtime.atomic import atomic_write_text, prepare_output
from ..runtime.output_lock import OutputLock

PLAN_FILE = "plan.json"


@dataclass(frozen=True)
class Shard:
    """Items (image names, or pairs of them) done by one task; ``id`` names its files."""

    items: tuple
    id: str

    @classmethod
    def of(cls, planned: Sequence, items: Sequence | None = None) -> Shard:
        """The shard planned with ``planned`` that does ``items`` of them (default: all)."""
        digest = hashlib.sha1(json.dumps(list(planned)).encode()).hexdigest()[:20]
        return cls(tuple(planned if items is None else items), digest)

    def split(self) -> list[Shard]:
        """One shard per item."""
        return [Shard.of([item]) for item in self.items]


def make_shards(items: Sequence, size: int, done: set[Hashable] = frozenset()) -> list[Shard]:
    """``items`` in order, ``size`` at a time, without those in ``done``.

    The shards are cut from all ``items`` and keep their names when some are done, so
    that a resumed run finds what it finished before.
    """
    shards = []
    for start in range(0, len(items), size):
        planned = items[start : start + size]
        todo = [item for item in planned if item not in done]
        if todo:
            shards.append(Shard.of(planned, todo))
    return shards


@dataclass(frozen=True)
class ShardFiles:
    """The files of one shard (see module doc)."""

    folder: Path
    shard_id: str

    @property
    def data(self) -> Path:
        return self.folder / f"{self.shard_id}.h5"

    @property
    def listing(self) -> Path:
        return self.folder / f"{self.shard_id}.txt"

    @property
    def record(self) -> Path:
        return self.folder / f"{self.shard_id}.json"

    def write_record(self, record: dict) -> None:
        """Mark the shard finished (atomically: a reader sees all of it or nothing)."""
        atomic_write_text(self.record, json.dumps(record))

    def read_record(self) -> dict | None:
        """The shard's record, or None while it is not finished."""
        try:
            return json.loads(self.record.read_text())
        except FileNotFoundError:
            return None

    def remove(self) -> None:
        for path in (self.record, self.data, self.listing):
            path.unlink(missing_ok=True)


class ShardFolder:
    """``<output>.shards/``: the shard files of one output, used by one driver at a time.

    It remembers the provenance it was made for: shards of other settings (or all of
    them, with ``overwrite``) are discarded, the output itself being what decides
    whether a run may go on (its sink refuses other settings).

    Raises:
        OutputBusyError: another driver works on it.
        OutputPathError: it cannot be made.
    """

    def __init__(self, output: Path, attrs: dict, overwrite: bool = False) -> None:
        self.path = Path(output).with_name(Path(output).name + ".shards")
        prepare_output(self.path)
        self._lock = OutputLock(self.path)
        plan = self.path / PLAN_FILE
        try:
            same = json.loads(plan.read_text()) == attrs
        except (FileNotFoundError, ValueError):
            same = False
        if overwrite or not same:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path.mkdir()
            atomic_write_text(plan, json.dumps(attrs))

    def files(self, shard: Shard) -> ShardFiles:
        return ShardFiles(self.path, shard.id)

    def close(self, complete: bool) -> None:
        """Release the folder; a ``complete`` run removes it (an interrupted one keeps
        its finished shards for the rerun)."""
        if complete:
            shutil.rmtree(self.path, ignore_errors=True)
        self._lock.release()
