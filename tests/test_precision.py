"""bf16 compute: the choice of precision, the exact bf16 ReLU, and descriptors that agree.

Agreement is measured on the committed rot90 pair (an OpenCV sample crop, never trained
on) with the shipped weights: bf16 against fp32 descriptors of the same 512 DoG
keypoints. Measured on an Intel Xeon (AMX-BF16): mean cosine >= 0.99998 and >= 99.4 % of
nearest neighbours across the pair identical for gift, gift-r and vcnn; the bounds below
leave 50x the measured cosine loss and about 2.5 points on the neighbours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import read_image
from giftcli.model.networks import relu_
from giftcli.model.precision import cpu_has_native_bf16, resolve_precision

PAIR = Path(__file__).parent / "data" / "rot90"
MIN_MEAN_COSINE = 0.999
MIN_SAME_NEIGHBOUR = 0.97


def test_resolve_precision():
    assert resolve_precision("fp32") == "fp32"
    assert resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_has_native_bf16() else "fp32")
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        resolve_precision("fp16")


def test_bf16_relu_is_exact():
    x = torch.randn(4, 16, 9, 7).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    x[0, 0, 0, :3] = torch.tensor([0.0, -0.0, float("-inf")])
    expected = F.relu(x)
    with torch.no_grad():
        out = relu_(x.clone())
    assert torch.equal(out, expected)  # same values (PyTorch keeps -0.0 where we give +0.0)
    assert (out.view(torch.int16) >= 0).all()
    assert out.is_contiguous(memory_format=torch.channels_last)
    y = torch.randn(5, requires_grad=True)  # with autograd: PyTorch's own ReLU
    relu_(y * 1.0).sum().backward()
    assert torch.equal(y.grad, (y > 0).float())


@pytest.fixture(scope="module")
def pair():
    images = [read_image(PAIR / n) for n in ("1.png", "2.png")]
    detector = DoGDetector(max_keypoints=512)
    return images, [detector.detect(im) for im in images]


EMULATED_BF16 = [] if cpu_has_native_bf16() else [pytest.mark.slow]
"""Where bf16 is emulated (no AVX-512-BF16 or AMX) the larger groups take minutes: they
run with ``make test-slow``, ``gift`` and ``vcnn`` in every run."""


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("gift-dw", marks=EMULATED_BF16),
        "gift",
        pytest.param("gift-r", marks=EMULATED_BF16),
        "vcnn",
        pytest.param("gift-xf-fast", marks=EMULATED_BF16),  # XFeat's network under autocast
    ],
)
def test_bf16_descriptors_agree_with_fp32(name, pair):
    images, keypoints = pair
    described = {
        p: [
            load_descriptor(name, "cpu", precision=p).describe(im, k)
            for im, k in zip(images, keypoints, strict=True)
        ]
        for p in ("fp32", "bf16")
    }
    for a, b in zip(described["fp32"], described["bf16"], strict=True):
        assert a.dtype == b.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-5)
        assert (a * b).sum(1).mean() >= MIN_MEAN_COSINE
    nn = {p: (d[0] @ d[1].T).argmax(1) for p, d in described.items()}
    assert (nn["fp32"] == nn["bf16"]).mean() >= MIN_SAME_NEIGHBOUR
