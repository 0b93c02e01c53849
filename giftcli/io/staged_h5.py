"""HDF5 files as gift writes them: crash-safe and resumable, by :class:`StagedH5Writer`
(features and matches files alike; :mod:`giftcli.io.h5_reading` reads them).

Crash safety: items are first *staged*, each as its own atomically renamed ``.npz`` in
``<output>.staging/``, or many at once as an HDF5 file of the output's layout (a shard a
cluster worker finished: :meth:`StagedH5Writer.put_file`, hard linked, not copied, where
the filesystem allows); a commit copies the old output to a temporary file, adds the
staged items (HDF5's own object copy for a staged file's groups) and atomically replaces
the output. A kill at any moment leaves the output
either as it was or complete, and a rerun commits what was staged. Commits come after
``commit_every`` items or half as many items as the output holds, whichever is more, so
the copies cost time linear in the output's final size. A commit only ever adds items,
except the last one of an ``overwrite`` run, which replaces the output.

One writer at a time: the writer holds :class:`giftcli.runtime.output_lock.OutputLock` on
the output (and so on its staging folder) from start to :meth:`StagedH5Writer.close` or
:meth:`StagedH5Writer.abort`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import h5py
import numpy as np

from ..runtime.atomic import (
    atomic_write_text,
    prepare_output,
    remove_stale_temporaries,
    temporary_path,
)
from ..runtime.errors import GiftError
from ..runtime.output_lock import OutputLock
from .h5_reading import H5FileError, gift_written, list_h5_names, open_h5, read_attrs

logger = logging.getLogger("giftcli")


class OutputMismatchError(GiftError, ValueError):
    """An existing output was written with other settings than the current run."""


def _fsync(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def _link_create_parents() -> h5py.h5p.PropLCID:
    """A link-creation property list that makes missing parent groups."""
    lcpl = h5py.h5p.create(h5py.h5p.LINK_CREATE)
    lcpl.set_create_intermediate_group(True)
    return lcpl


def _copy_or_replace(src: h5py.File, dst: h5py.File, name: str, lcpl: h5py.h5p.PropLCID) -> int:
    """Copy the group ``name`` (a path) of ``src`` with all it holds to the same path in
    ``dst`` (HDF5's ``H5Ocopy``; ``lcpl`` makes the missing parent groups), replacing one
    that is there; 1 if it is new, 0 if it replaced one."""
    try:
        h5py.h5o.copy(src.id, name.encode(), dst.id, name.encode(), lcpl=lcpl)
        return 1
    except RuntimeError:  # "destination object already exists" (or a real failure)
        if name not in dst:
            raise
    del dst[name]
    h5py.h5o.copy(src.id, name.encode(), dst.id, name.encode(), lcpl=lcpl)
    return 0


def _copy_items(src: h5py.File, dst: h5py.File, names: list[str], lcpl: h5py.h5p.PropLCID) -> int:
    """Copy the items ``names``, all that ``src`` holds, to ``dst``: a top-level group
    that ``dst`` lacks whole (one ``H5Ocopy`` for all its items), the others one by one
    (:func:`_copy_or_replace`); returns how many are new in ``dst``."""
    by_top: dict[str, list[str]] = {}
    for name in names:
        by_top.setdefault(name.partition("/")[0], []).append(name)
    added = 0
    for top, items in by_top.items():
        if not dst.id.links.exists(top.encode()):
            h5py.h5o.copy(src.id, top.encode(), dst.id, top.encode())
            added += len(items)
        else:
            added += sum(_copy_or_replace(src, dst, name, lcpl) for name in items)
    return added


def _staged_names(staged: Path) -> list[str]:
    """The names a file staged by :meth:`StagedH5Writer.put_file` brings."""
    return json.loads(staged.with_suffix(".names").read_text())


class StagedH5Writer:
    """Resumable, crash-safe writer of groups into one HDF5 file (see module doc).

    Args:
        path: the output file (missing folders are created).
        attrs: root attributes describing how the content was made. An existing
            output (or staging folder) with different values for these keys is an
            error unless ``overwrite``.
        overwrite: start afresh: existing content and staged work are discarded; the
            old output stays in place until :meth:`close` replaces it.
        commit_every: commit after this many staged items at least (and after half
            the output's item count once that is larger).
        unit: what an item is (``"image"``, ``"pair"``), for messages.

    Raises:
        OutputBusyError: another process is writing ``path``.
        OutputMismatchError: the output was made with other settings.
        H5FileError: the output or its staging folder cannot be read.
        OutputPathError: ``path`` cannot be written.
    """

    def __init__(
        self,
        path: Path,
        attrs: dict,
        overwrite: bool = False,
        commit_every: int = 500,
        unit: str = "item",
    ) -> None:
        self.path = Path(path)
        self.stage = self.path.with_name(self.path.name + ".staging")
        self.attrs = {k: v for k, v in attrs.items() if v is not None}
        self.commit_every = commit_every
        self.unit = unit
        self._since_commit = 0
        self._committed = 0  # items in the output
        prepare_output(self.path)
        self._lock = OutputLock(self.path)
        try:
            self._start(overwrite)
        except BaseException:
            self._lock.release()
            raise

    def _start(self, overwrite: bool) -> None:
        remove_stale_temporaries(self.path)
        if overwrite and self.stage.exists():
            shutil.rmtree(self.stage)
        meta = self._read_meta()
        if meta is not None:
            self._check_same(meta["attrs"], f"staged work in {self.stage}")
            self.fresh = meta["fresh"]
        else:
            self.fresh = overwrite or not self.path.exists()
            if not self.fresh:
                try:
                    self._check_same(read_attrs(self.path), str(self.path))
                except H5FileError as e:
                    raise H5FileError(
                        f"{e}; pass --overwrite to replace it, or choose another output"
                    ) from e
            self.stage.mkdir(exist_ok=True)
            self._write_meta()
        if not self.fresh and self.path.exists():
            self._committed = len(list_h5_names(self.path))

    def _read_meta(self) -> dict | None:
        meta_path = self.stage / "meta.json"
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text())
        except ValueError as e:  # not UTF-8, or not JSON
            meta, reason = None, str(e)
        else:
            reason = "expected {'attrs': {...}, 'fresh': true|false}"
        if (
            not isinstance(meta, dict)
            or not isinstance(meta.get("attrs"), dict)
            or not isinstance(meta.get("fresh"), bool)
        ):
            raise H5FileError(
                f"{meta_path}: unreadable staging metadata ({reason}); "
                f"remove {self.stage} or pass --overwrite"
            )
        return meta

    def _write_meta(self) -> None:
        meta = {"attrs": self.attrs, "fresh": self.fresh}
        atomic_write_text(self.stage / "meta.json", json.dumps(meta))

    def _check_same(self, existing: dict, where: str) -> None:
        """Refuse to add to ``where`` unless it records every one of :attr:`attrs` with
        the same value (any gift version): a file that another tool wrote (hloc's, without
        ``gift_version``) cannot be checked to agree."""
        again = "pass --overwrite or choose another output"
        if gift_written(self.attrs) and not gift_written(existing):
            raise OutputMismatchError(
                f"{where}: not written by gift (no gift_version attribute), so what it "
                f"holds cannot be checked against this run; {again}"
            )
        for key, value in self.attrs.items():
            if key == "gift_version":
                continue
            if key not in existing:
                raise OutputMismatchError(
                    f"{where} does not say its {key} (this run: {value!r}); {again}"
                )
            if existing[key] != value:
                raise OutputMismatchError(
                    f"{where} was made with {key}={existing[key]!r}, not {value!r}; {again}"
                )

    def _staged(self) -> list[Path]:
        """Staged items (``.npz``) and staged files of items (``.h5``), in commit order."""
        return sorted([*self.stage.glob("*.npz"), *self.stage.glob("*.h5")])

    def _replaces_old(self) -> bool:
        """Whether a commit now would replace an older output by a fresh, partial one."""
        return self.fresh and self.path.exists()

    def done_names(self) -> set[str]:
        """Names already in the output (unless starting afresh) or staged."""
        done = set()
        if not self.fresh and self.path.exists():
            done.update(list_h5_names(self.path))
        for f in self._staged():
            if f.suffix == ".h5":
                done.update(_staged_names(f))
                continue
            with np.load(f) as z:
                done.add(str(z["__name__"]))
        return done

    def done_values(self, key: str) -> dict[str, np.ndarray | None]:
        """The dataset ``key`` of every item of :meth:`done_names` (None where an item
        lacks it), read from the output and the staged work."""
        values: dict[str, np.ndarray | None] = {}

        def read(f: h5py.File, names: list[str]) -> None:
            for name in names:
                entry = f[name]
                values[name] = entry[key][()] if key in entry else None

        if not self.fresh and self.path.exists():
            with open_h5(self.path) as f:
                read(f, list_h5_names(self.path))
        for sf in self._staged():
            if sf.suffix == ".h5":
                with open_h5(sf) as f:
                    read(f, _staged_names(sf))
                continue
            with np.load(sf) as z:
                values[str(z["__name__"])] = z[key] if key in z.files else None
        return values

    def put(self, name: str, datasets: dict[str, np.ndarray]) -> None:
        """Stage one group (durably; it reaches the output at the next commit)."""
        digest = hashlib.sha1(name.encode()).hexdigest()
        target = self.stage / f"{digest}.npz"
        tmp = self.stage / f"{digest}.npz.tmp"  # not "*.npz": a torn write is never read
        with open(tmp, "wb") as f:
            np.savez(f, __name__=np.array(name), **datasets)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        self._staged_items(1)

    def put_file(self, source: Path, names: list[str]) -> None:
        """Stage ``source``, an HDF5 file of the output's layout that its writer finished
        (synced) and whose items are ``names`` (all it holds), as durably as
        :meth:`put`: the list of names, then ``source`` itself, hard linked (copied
        where links cannot be made). Items the output holds already are replaced."""
        source = Path(source)
        digest = hashlib.sha1(str(source.absolute()).encode()).hexdigest()
        target = self.stage / f"{digest}.h5"
        atomic_write_text(target.with_suffix(".names"), json.dumps(list(names)))
        tmp = self.stage / f"{digest}.h5.tmp"  # not "*.h5": a torn copy is never read
        tmp.unlink(missing_ok=True)
        try:
            os.link(source, tmp)
        except OSError:  # another filesystem, or one without hard links
            shutil.copyfile(source, tmp)
            _fsync(tmp)
        os.replace(tmp, target)
        self._staged_items(len(names))

    def _staged_items(self, count: int) -> None:
        self._since_commit += count
        due = self._since_commit >= max(self.commit_every, self._committed // 2)
        if due and not self._replaces_old():
            self.commit()

    def commit(self) -> None:
        """Merge staged groups into the output atomically.

        Nothing staged, nothing written: a rerun with nothing to do leaves the output
        as it is, and an output is never replaced by an empty one (a new output is
        still created empty).
        """
        staged = self._staged()
        if not staged and self.path.exists():
            return
        tmp = temporary_path(self.path)
        tmp.unlink(missing_ok=True)
        keep_old = not self.fresh and self.path.exists()
        committed = self._committed if keep_old else 0
        if keep_old:
            shutil.copyfile(self.path, tmp)
        lcpl = _link_create_parents()
        with h5py.File(tmp, "a" if keep_old else "w") as f:
            for key, value in self.attrs.items():
                f.attrs[key] = value
            for sf in staged:
                if sf.suffix == ".h5":
                    with open_h5(sf) as src:
                        committed += _copy_items(src, f, _staged_names(sf), lcpl)
                    continue
                with np.load(sf) as z:
                    name = str(z["__name__"])
                    if name in f:
                        del f[name]
                    else:
                        committed += 1
                    group = f.create_group(name)
                    for key in z.files:
                        if key != "__name__":
                            group.create_dataset(key, data=z[key])
        _fsync(tmp)
        os.replace(tmp, self.path)
        self.fresh, self._committed = False, committed
        self._write_meta()
        for sf in staged:
            sf.unlink()
            sf.with_suffix(".names").unlink(missing_ok=True)
        self._since_commit = 0

    def close(self) -> None:
        """Final commit; removes the staging folder and releases the output."""
        try:
            self.commit()
            shutil.rmtree(self.stage, ignore_errors=True)
        finally:
            self._lock.release()

    def abort(self) -> None:
        """Stop early (after an error or Ctrl-C), keeping every finished item.

        They are committed when that only adds to the output. An unfinished
        ``overwrite`` leaves the old output as it was and its items staged, for a rerun
        without ``overwrite`` to resume. Each case is logged as one warning.
        """
        try:
            staged = sum(len(_staged_names(f)) if f.suffix == ".h5" else 1 for f in self._staged())
            if staged and self._replaces_old():
                logger.warning(
                    "%s: left as it was (--overwrite did not finish); %d new %s(s) staged "
                    "in %s, rerun without --overwrite to resume",
                    self.path,
                    staged,
                    self.unit,
                    self.stage,
                )
                return
            if staged:
                self.commit()
                logger.warning(
                    "%s: %d more %s(s) saved (%d in all); a rerun resumes from there",
                    self.path,
                    staged,
                    self.unit,
                    self._committed,
                )
            shutil.rmtree(self.stage, ignore_errors=True)
        finally:
            self._lock.release()
