"""The Dask side: the cluster ``--cluster`` names, and running shard tasks on it.

``local:N`` starts a local cluster of N worker processes (one compute thread each, as
Dask sets them up) for the duration of the command; ``tcp://HOST:PORT`` connects to an
existing scheduler, whatever started it (``dask scheduler`` and ``dask worker``, or
Dask's SLURM / Kubernetes deployments).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ..runtime.errors import GiftError
from ..runtime.progress import progress_bar
from .shards import Shard, ShardFolder

logger = logging.getLogger("giftcli")

RETRIES = 2
"""Times a failed shard task is run again before it counts as failed (a task whose
worker dies is rerun elsewhere by Dask itself, up to its ``allowed-failures``)."""


class ClusterError(GiftError, RuntimeError):
    """A cluster that cannot be used, or shards that cannot be; the message says why."""


@dataclass(frozen=True)
class ClusterSpec:
    """Where to run: ``workers`` local processes, or the scheduler at ``address``."""

    workers: int | None = None
    address: str | None = None

    @classmethod
    def parse(cls, text: str) -> ClusterSpec:
        """``local:N`` or ``tcp://HOST:PORT``.

        Raises:
            ValueError: anything else (the message says what is expected).
        """
        local = re.fullmatch(r"local:(\d+)", text)
        if local and int(local.group(1)) > 0:
            return cls(workers=int(local.group(1)))
        if re.fullmatch(r"(tcp|tls)://[^\s:/]+:\d+", text):
            return cls(address=text)
        raise ValueError(
            f"{text!r}: expected local:N (N worker processes on this machine) or "
            "tcp://HOST:PORT (a running Dask scheduler)"
        )

    def __str__(self) -> str:
        return self.address or f"local:{self.workers}"


def require_dask(spec: ClusterSpec):
    """The ``distributed`` module.

    Raises:
        ClusterError: Dask is not installed.
    """
    try:
        import distributed
    except ImportError as e:
        raise ClusterError(
            f"--cluster {spec}: needs Dask, which is not installed: pip install 'gift[cluster]'"
        ) from e
    return distributed


@contextlib.contextmanager
def connect(spec: ClusterSpec) -> Iterator:
    """A ``distributed.Client`` of the cluster ``spec`` names (a local one is shut down
    on leaving).

    Raises:
        ClusterError: Dask is not installed, or no scheduler answers at the address.
    """
    distributed = require_dask(spec)
    if spec.workers is not None:
        saved = dict(os.environ)  # Dask's nanny sets its workers' environment in this one
        with (
            distributed.LocalCluster(
                n_workers=spec.workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # not Dask's fixed port
                silence_logs=logging.ERROR,
            ) as cluster,
            distributed.Client(cluster) as client,
        ):
            try:
                yield client
            finally:
                os.environ.clear()
                os.environ.update(saved)
        return
    try:
        client = distributed.Client(spec.address, timeout="20s")
    except OSError as e:
        raise ClusterError(f"--cluster {spec}: no Dask scheduler answers there ({e})") from e
    with client:
        yield client


def _reason(error: Exception) -> str:
    from distributed import KilledWorker

    if isinstance(error, KilledWorker):
        return "its worker died on every try (out of memory, or a crash in a library?)"
    return f"failed on every try ({type(error).__name__}: {error})"


Merge = Callable[[Shard, dict, Path], None]
"""``merge(shard, record, data)``: put a finished shard (its record, its data file)
into the outputs."""


def run_shards(
    spec: ClusterSpec,
    work: Path,
    attrs: dict,
    task: Callable,
    job: object,
    shards: list[Shard],
    merge: Merge,
    *,
    plugin: object | None = None,
    overwrite: bool = False,
    progress: bool = False,
    label: str = "shards",
) -> dict:
    """Run ``shards`` on the cluster ``spec`` with their files in the :class:`ShardFolder`
    of ``work`` (made for ``attrs``), after sending ``plugin`` (a ``WorkerPlugin``
    named by its ``NAME``) to the workers; see :class:`ShardRunner`.

    Returns:
        ``{item: reason}`` of the items that failed.
    """
    with connect(spec) as client:
        if plugin is not None:
            client.register_plugin(plugin, name=plugin.NAME)
        folder = ShardFolder(work, attrs, overwrite)
        try:
            failed = ShardRunner(client, folder, task, job).run(shards, merge, progress, label)
        except BaseException:
            folder.close(complete=False)
            raise
        folder.close(complete=True)
    return failed


class ShardRunner:
    """Runs ``task(job, folder, shard)`` for shards on a Dask client and hands each
    finished shard to ``merge``, in plan order.

    All shards are submitted at once, earlier ones first. A shard that a previous run
    finished is merged without running it again. A task that raises is retried
    (:data:`RETRIES`); one that still fails is split into single items, each run
    alone, and an item that fails on its own is reported, not raised. A
    :class:`~giftcli.errors.GiftError` (unusable weights, an unwritable shard folder)
    stops the run: it would fail every shard alike.
    """

    def __init__(self, client, folder: ShardFolder, task: Callable, job) -> None:
        self.client, self.folder, self.task, self.job = client, folder, task, job
        self.futures: dict[str, object] = {}
        self.failed: dict = {}

    def _submit(self, shard: Shard, priority: int) -> None:
        if self.folder.files(shard).read_record() is None:
            self.futures[shard.id] = self.client.submit(
                self.task,
                self.job,
                self.folder.path,
                shard,
                retries=RETRIES,
                pure=False,
                priority=priority,
            )

    def run(
        self,
        shards: list[Shard],
        merge: Merge,
        progress: bool = False,
        label: str = "shards",
    ) -> dict:
        """Run and merge every shard; returns ``{item: reason}`` of the items that failed."""
        resumed = sum(self.folder.files(s).read_record() is not None for s in shards)
        if resumed:
            logger.info("%d finished shard(s) of an earlier run found, merging them", resumed)
        try:
            for index, shard in enumerate(shards):
                self._submit(shard, -index)
            with progress_bar(shards, label, progress and bool(shards)) as bar:
                for shard in bar:
                    self._finish(shard, merge)
        finally:
            self.client.cancel(list(self.futures.values()))
        return self.failed

    def _finish(self, shard: Shard, merge: Merge) -> None:
        files = self.folder.files(shard)
        future = self.futures.pop(shard.id, None)
        if future is not None:
            try:
                future.result()
            except GiftError:
                raise
            except Exception as e:  # noqa: BLE001 - a task's own failure, reported below
                if len(shard.items) == 1:
                    self.failed[shard.items[0]] = _reason(e)
                    return
                logger.warning(
                    "a shard of %d (from %s) %s; running its items one by one",
                    len(shard.items),
                    shard.items[0],
                    _reason(e),
                )
                singles = shard.split()
                for single in singles:
                    self._submit(single, 1)
                for single in singles:
                    self._finish(single, merge)
                return
        record = files.read_record()
        if record is None:
            raise ClusterError(
                f"{files.record}: a worker finished this shard, but this machine does not "
                "see its files; the output's folder must be on a filesystem that the "
                "workers share, at the same path"
            )
        merge(shard, record, files.data)
        files.remove()
