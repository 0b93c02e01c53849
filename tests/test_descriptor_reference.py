"""Every descriptor gives, on one fixed image and its fixed DoG keypoints, the descriptors
recorded in tests/data/descriptor_reference.npz (fp32, the shipped weights): a change of
how descriptors are defined, loaded or computed that changes what they give shows here.

A descriptor added on purpose, or a change of output meant, writes the file anew:
``python tests/test_descriptor_reference.py --write``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import make_detector
from giftcli.model.registry import DESCRIPTORS
from giftcli.types import Keypoints

REFERENCE = Path(__file__).parent / "data" / "descriptor_reference.npz"
KEYPOINT_ARRAYS = ("xy", "scores", "sizes", "angles", "octaves")
TOLERANCE = 1e-5
"""Per element, on unit descriptors: other CPUs' kernels round differently (the file was
written on AMD EPYC Zen 3, where a rerun agrees to the bit; ``gift-xf-lite``'s entry, made
anew for its ``level_stride``, on AMD EPYC Zen 5)."""


def describe(name: str, image: np.ndarray, keypoints: Keypoints) -> np.ndarray:
    return load_descriptor(name, "cpu", precision="fp32").describe(image, keypoints)


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as z:
        return {k: z[k] for k in z.files}


def test_the_reference_holds_every_descriptor(reference):
    assert set(reference) - {"image", *KEYPOINT_ARRAYS} == set(DESCRIPTORS)


@pytest.mark.parametrize("name", DESCRIPTORS)
def test_a_descriptor_gives_its_reference(reference, name):
    keypoints = Keypoints(*(reference[k] for k in KEYPOINT_ARRAYS))
    got = describe(name, reference["image"], keypoints)
    assert got.dtype == np.float32 and got.shape == reference[name].shape
    np.testing.assert_allclose(got, reference[name], rtol=0, atol=TOLERANCE)


def write_reference() -> None:
    """The fixed image (a seeded texture), its 40 strongest DoG keypoints, and every
    descriptor of them."""
    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import make_texture

    image = make_texture(144, 176, seed=7)
    keypoints = make_detector("dog", max_keypoints=40).detect(image)
    arrays = dict(zip(KEYPOINT_ARRAYS, keypoints.arrays(), strict=True))
    outputs = {name: describe(name, image, keypoints) for name in DESCRIPTORS}
    np.savez_compressed(REFERENCE, image=image, **arrays, **outputs)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    write_reference()
