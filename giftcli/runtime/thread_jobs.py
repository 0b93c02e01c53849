"""Independent CPU torch jobs side by side in threads, one intra-op thread each.

The describe step is many small, independent passes (one CNN batch per warp size,
one group-CNN pass per keypoint chunk). PyTorch's intra-op threads split each pass
across the cores, which pays for the large convolutions but not for the many small
ops around them (normalisation, activations, sampling); running whole passes in
parallel threads keeps every core busy instead. Torch releases the GIL inside its
ops, so plain Python threads do run in parallel.

Results are the same as a sequential run: each job is the same computation, and
jobs never share outputs. On CUDA (asynchronous already), with one thread or inside
:func:`in_order`, the jobs run in the calling thread. A stage given as a :class:`JobPlan`
(its jobs and what joins their results) can share one run with other stages
(:func:`run_plans`), so that one stage's last jobs overlap another's.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")

_state = threading.local()


@contextlib.contextmanager
def in_order() -> Iterator[None]:
    """Within this block (in this thread), :func:`map_jobs` runs its jobs one after the
    other in the calling thread: the reference for the speed benchmark."""
    before = getattr(_state, "in_order", False)
    _state.in_order = True
    try:
        yield
    finally:
        _state.in_order = before


def job_slots(device: torch.device) -> int:
    """How many jobs :func:`map_jobs` runs at once on ``device`` (1: in the calling thread)."""
    if device.type != "cpu" or getattr(_state, "in_order", False):
        return 1
    return torch.get_num_threads()


def map_jobs(fn: Callable[[T], R], items: Sequence[T], device: torch.device) -> list[R]:
    """``[fn(x) for x in items]``, the jobs spread over :func:`job_slots` threads.

    With autograd on (training) the jobs run in order in the calling thread: autograd
    numbers its graph nodes per thread, and the backward pass adds the jobs' gradients
    in that order, so which thread ran which job would change the weights' last bits
    and a training run would not be bit-reproducible. PyTorch's thread count is
    restored afterwards.
    """
    threads = job_slots(device)
    if threads < 2 or len(items) < 2 or torch.is_grad_enabled():
        return [fn(x) for x in items]

    def job(x: T) -> R:
        with torch.no_grad():
            return fn(x)

    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(min(threads, len(items))) as pool:
            return list(pool.map(job, items))
    finally:
        torch.set_num_threads(threads)


@dataclass
class JobPlan(Generic[R]):
    """A stage as independent jobs and the step that joins their results (in job order)."""

    jobs: list[Callable[[], Any]]
    finish: Callable[[list[Any]], R]

    def run(self, device: torch.device) -> R:
        """This stage alone: its jobs through :func:`map_jobs`, then ``finish``."""
        return run_plans([self], device)[0]


def run_plans(plans: Sequence[JobPlan], device: torch.device) -> list[Any]:
    """Every plan's result, their jobs in one :func:`map_jobs` (plan by plan, in order)."""
    results = map_jobs(lambda job: job(), [job for plan in plans for job in plan.jobs], device)
    out, start = [], 0
    for plan in plans:
        out.append(plan.finish(results[start : start + len(plan.jobs)]))
        start += len(plan.jobs)
    return out
