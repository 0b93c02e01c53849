"""CPU runtime defaults, applied before torch loads (an explicit environment wins).

Huge pages for big tensors (page faults cost the CNN about 20 %), and OpenMP workers
that sleep instead of spinning (spinning on a busy 2-core machine made the CNN about 10x
slower). Measured in docs/performance.md.
"""

from __future__ import annotations

import os

DEFAULTS = {"THP_MEM_ALLOC_ENABLE": "1", "OMP_WAIT_POLICY": "PASSIVE"}


def apply_cpu_runtime_defaults() -> None:
    """Set :data:`DEFAULTS` in the environment where unset; call before importing torch."""
    for key, value in DEFAULTS.items():
        os.environ.setdefault(key, value)
