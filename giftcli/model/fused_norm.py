"""A native fused InstanceNorm + ReLU for inference on channels-last CPU maps.

PyTorch needs five to seven passes over a map for an instance norm and its ReLU (mean,
centre, square, mean, scale, clamp; a slow group norm in bfloat16); the C kernel in
``fused_norm.c`` makes two: one read for the statistics (summed in double), one in-place
read-write to normalise and clamp. docs/performance.md has the measurements.

The kernel is compiled on first use with the system C compiler (``$CC``, else ``cc``;
``-O3 -march=native``) into a per-user cache, ``$XDG_CACHE_HOME/gift`` (else
``~/.cache/gift``), keyed by the source, the compiler and the CPU, and published there
with an atomic rename, so concurrent first runs are safe (where the cache is not
writable, into a private temporary folder for the process). Where there is no compiler,
the build fails or ``GIFT_FUSED_NORM=0`` is set, :func:`instance_norm_` answers
``False`` and callers take the PyTorch path, which gives the same numbers to float
rounding.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import torch

from .. import __program__

SOURCE = Path(__file__).with_suffix(".c")
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-pthread")
ENV_SWITCH = "GIFT_FUSED_NORM"
BUILD_TIMEOUT_S = 120

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_tried = False
_enabled = True


def cache_dir() -> Path:
    """Where the compiled kernel is kept: ``$XDG_CACHE_HOME/gift`` or ``~/.cache/gift``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / __program__


def _cpu_signature() -> str:
    """The CPU's model and feature flags (``-march=native`` code is only valid there)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() + platform.machine()
    keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features"))]
    return "\n".join(dict.fromkeys(keep))


def _build(compiler: str, target: Path) -> None:
    """Compile :data:`SOURCE` into ``target``, atomically (a temporary file, then rename)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=".so")
    os.close(fd)
    try:
        subprocess.run(
            [compiler, *FLAGS, "-o", tmp, str(SOURCE), "-lm"],
            check=True,
            capture_output=True,
            timeout=BUILD_TIMEOUT_S,
        )
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> ctypes.CDLL | None:
    """The compiled kernel, built on first use; ``None`` where it cannot be built.

    Where the cache cannot be written or loaded from (a read-only home, a ``noexec``
    mount), the kernel is built into a private temporary folder for this process alone,
    loaded, and the folder removed.
    """
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        return None
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), compiler.encode(), " ".join(FLAGS).encode()):
        key.update(part + b"\0")
    key.update(_cpu_signature().encode())
    name = f"fused_norm-{key.hexdigest()[:16]}.so"
    try:
        target = cache_dir() / name
        if not target.exists():
            _build(compiler, target)
        library = ctypes.CDLL(str(target))
    except subprocess.SubprocessError:
        return None
    except (OSError, RuntimeError):  # RuntimeError: no home folder to find
        try:
            with tempfile.TemporaryDirectory(prefix="gift-") as private:
                _build(compiler, Path(private) / name)
                library = ctypes.CDLL(str(Path(private) / name))
        except (OSError, subprocess.SubprocessError):
            return None
    fn = library.gift_instance_norm
    fn.restype = ctypes.c_int
    fn.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int64,
        ctypes.c_int64,
        ctypes.c_int64,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_double,
        ctypes.c_int,
    ]
    return library


def library() -> ctypes.CDLL | None:
    """The loaded kernel, or ``None`` (no compiler, a failed build, ``GIFT_FUSED_NORM=0``)."""
    global _library, _tried
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return None
    with _lock:
        if not _tried:
            _library = _load()
            _tried = True
    return _library


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within this block, :func:`instance_norm_` declines in every thread (the describe
    passes run in worker threads): the PyTorch path runs instead, the reference for tests
    and the speed benchmark. Process-wide; not meant to be entered by two threads at once."""
    global _enabled
    before = _enabled
    _enabled = False
    try:
        yield
    finally:
        _enabled = before


def instance_norm_(x: torch.Tensor, eps: float, relu: bool) -> bool:
    """Normalise ``x`` (N, C, H, W) in place per image and channel, then ReLU if ``relu``.

    Runs only for a CPU float32 or bfloat16 map stored channels-last, with autograd
    off, 1-512 channels and 1+ pixels; returns whether it ran (``False``: ``x``
    untouched, use the PyTorch path).
    """
    if (
        not _enabled
        or torch.is_grad_enabled()
        or x.device.type != "cpu"
        or x.dtype not in (torch.float32, torch.bfloat16)
        or x.dim() != 4
        or not x.is_contiguous(memory_format=torch.channels_last)
    ):
        return False
    n, c, h, w = x.shape
    lib = library()
    if lib is None:
        return False
    status = lib.gift_instance_norm(
        x.data_ptr(),
        n,
        h * w,
        c,
        int(x.dtype == torch.bfloat16),
        int(relu),
        eps,
        torch.get_num_threads(),
    )
    return status == 0
