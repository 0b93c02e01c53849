"""The descriptor on every worker, from weights sent once per worker.

:class:`DescriptorPlugin` carries the weights files and their manifest entries (not a path:
workers need not see the driver's weights folder). Dask hands it to every worker that
joins the cluster, restarted ones included; each loads the model through
:func:`giftcli.features.descriptors.load_descriptor`, which checks the file's sha256 against the
manifest entry there, and the plugin checks that it is the sha256 the driver loaded.

It also gives the worker process back glibc's adaptive ``malloc``: Dask's nanny starts
workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which turns off glibc's adaptive mmap
threshold, so that every large tensor is mapped and page-faulted anew (gift extracted
about 1.25x slower with it: docs/performance.md).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

from distributed import WorkerPlugin, get_worker

from .. import __version__
from ..features.descriptors import AnyDescriptor, load_descriptor
from ..model.registry import descriptor_spec
from ..model.weights import (
    WeightsError,
    backbone_dir,
    entry_file,
    read_manifest,
    weights_dir,
)
from .engine import ClusterError

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""glibc's ``mallopt`` parameters."""
MMAP_THRESHOLD = 32 << 20
"""The largest mmap threshold glibc's adaptive ``malloc`` reaches on 64-bit Linux (its
trim threshold is twice that)."""


def adaptive_malloc() -> None:
    """Undo a ``MALLOC_TRIM_THRESHOLD_`` in this process's environment (see module doc)."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: the variable means nothing here
        return
    libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    libc.mallopt(M_TRIM_THRESHOLD, 2 * MMAP_THRESHOLD)


class DescriptorPlugin(WorkerPlugin):
    """Builds the driver's descriptor on a worker (see module doc)."""

    NAME = "gift-descriptor"

    def __init__(
        self,
        name: str,
        device: str,
        precision: str,
        sha256: str,
        files: dict[str, tuple[dict, bytes]] | None = None,
    ) -> None:
        self.name, self.device, self.precision, self.sha256 = name, device, precision, sha256
        self.files = files or {}
        self.gift_version = __version__
        self._descriptor: AnyDescriptor | None = None

    @classmethod
    def of(cls, descriptor: AnyDescriptor, device: str, weights: Path | None) -> DescriptorPlugin:
        """The plugin for a descriptor the driver built from the folder ``weights``
        (default: :func:`giftcli.model.weights.weights_dir`), with every weights file
        it loads: a learned model's own, and XFeat's for ``gift-xf``, ``gift-xf-s`` and
        ``xfeat``.

        Raises:
            WeightsError: the weights file changed since the driver loaded it.
        """
        directory = weights or weights_dir()
        entries = descriptor_spec(descriptor.name).weights_entries()
        own_name = entries[0] if entries else None  # the descriptor's own file
        needed = {  # a model's XFeat backbone comes from where the model finds it
            entry: backbone_dir(directory) if entry != own_name else directory for entry in entries
        }
        files = {}
        for name, folder in needed.items():
            entry = read_manifest(folder)[name]
            files[name] = (entry, entry_file(entry, folder).read_bytes())
        own = files.get(own_name)
        if own is not None and hashlib.sha256(own[1]).hexdigest() != descriptor.sha256:
            path = directory / own[0]["file"]
            raise WeightsError(f"{path}: changed since it was loaded; run the command again")
        return cls(descriptor.name, device, descriptor.precision, descriptor.sha256, files)

    def setup(self, worker=None) -> None:
        # What the tasks log, the driver reports from the shard records: not twice.
        logging.getLogger("giftcli").addHandler(logging.NullHandler())
        adaptive_malloc()
        self.descriptor()

    def descriptor(self) -> AnyDescriptor:
        """The descriptor, built on the first call.

        Raises:
            ClusterError: the worker has another gift version than the driver.
            WeightsError: the weights do not load, or have another sha256.
        """
        if self._descriptor is not None:
            return self._descriptor
        if self.gift_version != __version__:
            raise ClusterError(
                f"a worker runs gift {__version__}, the driver gift {self.gift_version}: "
                "install the same version on every machine of the cluster"
            )
        with tempfile.TemporaryDirectory(prefix="gift-weights-") as folder:
            directory = None
            if self.files:
                directory = Path(folder)
                manifest = {name: entry for name, (entry, _) in self.files.items()}
                (directory / "manifest.json").write_text(json.dumps(manifest))
                for entry, data in self.files.values():
                    (directory / entry["file"]).write_bytes(data)
            descriptor = load_descriptor(self.name, self.device, directory, self.precision)
        if descriptor.sha256 != self.sha256:
            raise WeightsError(
                f"{self.name}: a worker loaded weights with sha256 {descriptor.sha256}, "
                f"not the driver's {self.sha256}"
            )
        self._descriptor = descriptor
        return descriptor


def worker_descriptor() -> AnyDescriptor:
    """The descriptor of the worker this task runs on."""
    return get_worker().plugins[DescriptorPlugin.NAME].descriptor()
