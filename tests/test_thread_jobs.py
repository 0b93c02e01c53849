"""Jobs side by side in threads give the sequential results, in order; with autograd on
they run in order in the calling thread; PyTorch's thread count is left as it was."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from conftest import describe, torch_threads

from giftcli.features.detectors import DoGDetector
from giftcli.model.descriptor_models import build_model
from giftcli.model.registry import architecture
from giftcli.runtime.thread_jobs import JobPlan, in_order, job_slots, map_jobs, run_plans

CPU = torch.device("cpu")


@pytest.fixture
def two_threads():
    with torch_threads(2):
        yield


def test_results_come_back_in_order_and_the_thread_count_is_restored(two_threads) -> None:
    seen = []

    def job(x: int) -> int:
        seen.append(torch.get_num_threads())
        return x * x

    with torch.no_grad():
        assert map_jobs(job, list(range(9)), CPU) == [x * x for x in range(9)]
    assert seen == [1] * 9  # one intra-op thread per job
    assert torch.get_num_threads() == 2


def test_plans_run_together_each_finish_its_own_results(two_threads) -> None:
    """Stages run as one set of jobs: each plan's finish gets its own jobs' results, in
    order, and an empty plan its empty list."""
    threads = set()

    def job(tag: str, x: int) -> tuple[str, int]:
        threads.add(threading.get_ident())
        time.sleep(0.01)  # long enough for the second thread to take jobs too
        return tag, x

    squares = JobPlan([lambda x=x: job("a", x * x) for x in range(5)], lambda r: r)
    cubes = JobPlan([lambda x=x: job("b", x**3) for x in range(4)], lambda r: [v for _, v in r])
    empty = JobPlan([], lambda r: ("empty", r))
    with torch.no_grad():
        got = run_plans([squares, empty, cubes], CPU)
    assert got == [[("a", x * x) for x in range(5)], ("empty", []), [x**3 for x in range(4)]]
    assert len(threads) == 2  # side by side
    assert cubes.run(CPU) == [x**3 for x in range(4)]


def test_with_autograd_on_the_jobs_run_in_order_in_the_calling_thread(two_threads) -> None:
    """Training: one thread numbers the graph, so the backward pass sums alike every run."""
    w = torch.ones(3, requires_grad=True)

    def job(x: int) -> tuple[int, torch.Tensor]:
        return threading.get_ident(), w * x

    with torch.no_grad():
        threaded = map_jobs(job, [1, 2, 3], CPU)
    assert not any(y.requires_grad for _, y in threaded)
    assert threading.get_ident() not in {ident for ident, _ in threaded}
    ordered = map_jobs(job, [1, 2, 3], CPU)
    assert all(y.requires_grad for _, y in ordered)
    assert {ident for ident, _ in ordered} == {threading.get_ident()}


def test_an_error_in_a_job_reaches_the_caller(two_threads) -> None:
    def job(x: int) -> int:
        if x == 2:
            raise ValueError("bad item 2")
        return x

    with torch.no_grad(), pytest.raises(ValueError, match="bad item 2"):
        map_jobs(job, [1, 2, 3], CPU)
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("name", ["gift", "gift-dw"])
def test_descriptors_match_a_one_thread_run(name, texture, two_threads) -> None:
    torch.manual_seed(0)
    model = build_model(architecture(name)).eval()
    kps = DoGDetector(max_keypoints=300).detect(texture)
    parallel = describe(model, texture, kps.xy, kps.sizes, kps.angles)
    torch.set_num_threads(1)
    sequential = describe(model, texture, kps.xy, kps.sizes, kps.angles)
    assert parallel.shape == (len(kps.xy), model.dim) and len(kps.xy) > 100
    np.testing.assert_allclose(parallel, sequential, atol=1e-5)


def test_in_order_runs_the_jobs_in_the_calling_thread(two_threads) -> None:
    with in_order():
        ran_in = map_jobs(lambda _: threading.get_ident(), [1, 2, 3], CPU)
        assert job_slots(CPU) == 1
    assert ran_in == [threading.get_ident()] * 3
    assert job_slots(CPU) == 2 and job_slots(torch.device("cuda")) == 1
