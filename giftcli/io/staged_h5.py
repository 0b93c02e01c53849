"""HDF5 files as gift writes them: opened with clear errors, and written crash-safe and
resumable by :class:`StagedH5Writer` (features and matches files alike).

Crash safety: items are first *staged*, each as its own atomically renamed ``.npz`` in
``<output>.staging/``; a commit copies the old output to a temporary file, adds the
staged items and atomically replaces the output. A kill at any moment leaves the output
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

logger = logging.getLogger("giftcli")


class OutputMismatchError(GiftError, ValueError):
    """An existing output was written with other settings than the current run."""


class H5FileError(GiftError, ValueError):
    """An HDF5 file (or staging folder) that cannot be read; the message names it."""


def open_h5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading.

    Raises:
        H5FileError: a missing file, not an HDF5 file, or a truncated or corrupt one.
    """
    path = Path(path)
    try:
        return h5py.File(path, "r")
    except OSError as e:
        if not path.is_file():
            reason = "no such file"
        elif not h5py.is_hdf5(path):
            reason = "not an HDF5 file"
        else:
            reason = f"cannot read this HDF5 file, truncated or corrupt? ({e})"
        raise H5FileError(f"{path}: {reason}") from e


def list_h5_names(path: Path) -> list[str]:
    """Names of all groups that hold datasets (nested names returned whole), sorted."""
    names: set[str] = set()

    def visit(_: str, obj: h5py.HLObject) -> None:
        if isinstance(obj, h5py.Dataset):
            names.add(obj.parent.name.strip("/"))

    with open_h5(path) as f:
        f.visititems(visit)
    return sorted(names)


def read_attrs(path: Path) -> dict:
    """Root attributes of a gift HDF5 file as plain Python values."""
    with open_h5(path) as f:
        return {k: _plain(v) for k, v in f.attrs.items()}


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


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
        for key, value in self.attrs.items():
            if key in ("gift_version",):
                continue
            if key in existing and existing[key] != value:
                raise OutputMismatchError(
                    f"{where} was made with {key}={existing[key]!r}, not {value!r}; "
                    "pass --overwrite or choose another output"
                )

    def _staged(self) -> list[Path]:
        return sorted(self.stage.glob("*.npz"))

    def _replaces_old(self) -> bool:
        """Whether a commit now would replace an older output by a fresh, partial one."""
        return self.fresh and self.path.exists()

    def done_names(self) -> set[str]:
        """Names already in the output (unless starting afresh) or staged."""
        done = set()
        if not self.fresh and self.path.exists():
            done.update(list_h5_names(self.path))
        for f in self._staged():
            with np.load(f) as z:
                done.add(str(z["__name__"]))
        return done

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
        self._since_commit += 1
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
        with h5py.File(tmp, "a" if keep_old else "w") as f:
            for key, value in self.attrs.items():
                f.attrs[key] = value
            for sf in staged:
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
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self.fresh, self._committed = False, committed
        self._write_meta()
        for sf in staged:
            sf.unlink()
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
            staged = len(self._staged())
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
