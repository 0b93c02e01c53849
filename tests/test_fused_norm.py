"""The native fused InstanceNorm + ReLU: same numbers as the PyTorch path, safe fallbacks."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
from conftest import torch_threads

from giftcli.model import fused_norm
from giftcli.model.networks import InstanceNorm

needs_compiler = pytest.mark.skipif(
    shutil.which(os.environ.get("CC", "cc")) is None, reason="no C compiler to build the kernel"
)


def reference(x: torch.Tensor, relu: bool) -> torch.Tensor:
    """Instance norm in float64 (biased variance, eps 1e-5), then ReLU."""
    x = x.double()
    out = (x - x.mean((2, 3), keepdim=True)) / (
        x.var((2, 3), unbiased=False, keepdim=True) + 1e-5
    ).sqrt()
    return out.clamp_min(0) if relu else out


def sample_map(n: int, c: int, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
    """A channels-last map with an offset, a spread, and one constant channel."""
    torch.manual_seed(n * 1000 + c)
    x = torch.randn(n, c, h, w) * 3 + 5
    x[:, 0] = 2.5  # a constant channel: zero variance, normalised to 0
    return x.to(dtype).contiguous(memory_format=torch.channels_last)


@needs_compiler
def test_kernel_builds_where_a_compiler_exists():
    assert fused_norm.library() is not None


@needs_compiler
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("shape", [(3, 32, 37, 41), (1, 16, 90, 120), (2, 3, 5, 7), (4, 1, 9, 9)])
def test_float32_matches_pytorch(shape, relu, threads):
    x = sample_map(*shape, torch.float32)
    with torch_threads(threads), torch.no_grad():
        torch_path = x.clone(memory_format=torch.channels_last)
        with fused_norm.disabled():
            torch_path = InstanceNorm(inplace=True)(torch_path, relu=relu)
        fused = x.clone(memory_format=torch.channels_last)
        assert fused_norm.instance_norm_(fused, 1e-5, relu)
    assert fused.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(fused.double(), reference(x, relu), atol=1e-6, rtol=0)
    torch.testing.assert_close(fused, torch_path, atol=2e-6, rtol=0)


@needs_compiler
@pytest.mark.parametrize("relu", [False, True])
def test_bfloat16_within_one_rounding(relu):
    """bfloat16 output is the float64 result rounded once (relative error <= 2^-8)."""
    x = sample_map(2, 32, 40, 50, torch.bfloat16)
    fused = x.clone(memory_format=torch.channels_last)
    with torch.no_grad():
        assert fused_norm.instance_norm_(fused, 1e-5, relu)
    assert fused.dtype == torch.bfloat16
    ref = reference(x, relu)
    err = (fused.double() - ref).abs()
    assert (err <= ref.abs() * 2.0**-8 + 1e-6).all()
    if relu:
        assert (fused >= 0).all()


def test_declines_what_it_does_not_handle():
    """Autograd, NCHW, float64, too many channels: ``False`` and the map untouched."""
    cases = [
        sample_map(1, 8, 6, 6, torch.float32).requires_grad_(),
        sample_map(1, 8, 6, 6, torch.float32).contiguous(),
        sample_map(1, 8, 6, 6, torch.float64),
        sample_map(1, 600, 2, 2, torch.float32),
    ]
    for x in cases:
        before = x.detach().clone()
        with torch.set_grad_enabled(x.requires_grad):
            assert not fused_norm.instance_norm_(x, 1e-5, True)
        assert torch.equal(x.detach(), before)


def test_disabled_holds_in_worker_threads():
    """The describe passes run in worker threads: ``disabled()`` reaches them too."""
    x = sample_map(1, 4, 5, 5, torch.float32)
    with torch.no_grad(), fused_norm.disabled(), ThreadPoolExecutor(1) as pool:
        assert not pool.submit(fused_norm.instance_norm_, x, 1e-5, False).result()


def test_falls_back_when_the_build_fails(monkeypatch, tmp_path):
    """A compiler that fails: no kernel, nothing left in the cache, and the layer still
    normalises (PyTorch path)."""
    monkeypatch.setenv("CC", "false")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(fused_norm, "_tried", False)
    monkeypatch.setattr(fused_norm, "_library", None)
    assert fused_norm.library() is None
    assert list((tmp_path / "gift").iterdir()) == []
    x = sample_map(2, 8, 10, 12, torch.float32)
    with torch.no_grad():
        out = InstanceNorm(inplace=True)(x.clone(memory_format=torch.channels_last), relu=True)
    torch.testing.assert_close(out.double(), reference(x, True), atol=1e-6, rtol=0)


@needs_compiler
def test_builds_privately_when_the_cache_cannot_be_written(monkeypatch, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    monkeypatch.setattr(fused_norm, "_tried", False)
    monkeypatch.setattr(fused_norm, "_library", None)
    assert fused_norm.library() is not None
    assert blocker.read_text() == ""
    x = sample_map(2, 8, 10, 12, torch.float32)
    with torch.no_grad():
        assert fused_norm.instance_norm_(x, 1e-5, True)
    torch.testing.assert_close(
        x.double(), reference(sample_map(2, 8, 10, 12, torch.float32), True), atol=1e-6, rtol=0
    )


def test_switched_off_by_the_environment(monkeypatch):
    monkeypatch.setenv(fused_norm.ENV_SWITCH, "0")
    assert fused_norm.library() is None
    with torch.no_grad():
        assert not fused_norm.instance_norm_(sample_map(1, 4, 5, 5, torch.float32), 1e-5, False)


@needs_compiler
def test_two_first_runs_at_once_share_one_valid_build(tmp_path):
    """Two processes building into an empty cache at the same time both load the kernel;
    one library is left, no temporary files."""
    code = "from giftcli.model import fused_norm; assert fused_norm.library() is not None"
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env) for _ in range(2)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    built = list((tmp_path / "gift").iterdir())
    assert len(built) == 1 and built[0].name.startswith("fused_norm-")
