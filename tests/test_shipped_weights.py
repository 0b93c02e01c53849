"""Every shipped model loads through the manifest and matches a real 90-degree rotation.

tests/data/rot90 holds a 320x240 crop of OpenCV's sample ``home.jpg`` (an evaluation
image, never trained on) and the same crop turned 90 degrees clockwise with lower
contrast and sensor noise, plus the exact homography ``H_1_2``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from giftcli.descriptors import make_descriptor
from giftcli.detectors import DoGDetector
from giftcli.images import read_image
from giftcli.synthetic import project_points
from giftcli.weights import read_manifest, weights_dir

PAIR = Path(__file__).parent / "data" / "rot90"
SHIPPED = ["gift", "gift-r", "vcnn"]
# mutual-NN precision at 3 px that each model must reach; chance is well below 1 %
# (about 500 candidates, ~28 px^2 of 76,800 px^2 around the true match).
MIN_PRECISION = {"gift": 0.3, "gift-r": 0.5, "vcnn": 0.05}


def _mutual_nn_precision(name: str) -> tuple[float, int]:
    img0, img1 = read_image(PAIR / "1.png"), read_image(PAIR / "2.png")
    H = np.loadtxt(PAIR / "H_1_2")
    detector = DoGDetector(max_keypoints=512)
    desc = make_descriptor(name, "cpu")
    k0, k1 = detector.detect(img0), detector.detect(img1)
    d0, d1 = desc.describe(img0, k0), desc.describe(img1, k1)
    sim = d0 @ d1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    mutual = np.flatnonzero(nn10[nn01] == np.arange(len(d0)))
    err = np.linalg.norm(project_points(H, k0.xy[mutual]) - k1.xy[nn01[mutual]], axis=1)
    return float((err < 3).mean()), len(mutual)


def test_every_shipped_model_is_in_the_manifest() -> None:
    manifest = read_manifest(weights_dir())
    missing = [n for n in SHIPPED if n not in manifest]
    assert not missing, f"weights/manifest.json lacks {missing}"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_model_matches_a_90_degree_rotation(name: str) -> None:
    if name not in read_manifest(weights_dir()):
        pytest.fail(f"no shipped weights for {name}")
    precision, count = _mutual_nn_precision(name)
    assert count >= 50
    assert precision >= MIN_PRECISION[name], f"{name}: {precision:.3f} of {count} mutual matches"
