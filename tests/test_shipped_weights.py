"""Every shipped model loads through the manifest and is tested on a real 90-degree rotation.

tests/data/rot90 holds a 320x240 crop of OpenCV's sample ``home.jpg`` (an evaluation
image, never trained on) and the same crop turned 90 degrees clockwise with lower
contrast and sensor noise, plus the exact homography ``H_1_2``.

The score is the precision at 3 px of mutual nearest-neighbour matches between the
512 strongest DoG keypoints of each image. Chance is measured, not assumed: the same
matching with image 2's descriptors shuffled among its keypoints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from giftcli.data.synthetic_views import project_points
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import read_image
from giftcli.model.weights import read_manifest, weights_dir

PAIR = Path(__file__).parent / "data" / "rot90"
SHIPPED = ("gift", "gift-dw", "gift-r", "vcnn")
MIN_PRECISION = {"gift-dw": 0.48, "gift-r": 0.5, "gift": 0.25, "vcnn": 0.03}
"""Each model must reach this precision and ten times the measured chance level (about
half of what each shipped model measures; the values are in docs/model.md)."""


def _precision(d0: np.ndarray, d1: np.ndarray, xy0: np.ndarray, xy1: np.ndarray) -> float:
    sim = d0 @ d1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    mutual = np.flatnonzero(nn10[nn01] == np.arange(len(d0)))
    H = np.loadtxt(PAIR / "H_1_2")
    err = np.linalg.norm(project_points(H, xy0[mutual]) - xy1[nn01[mutual]], axis=1)
    return float((err < 3).mean()) if len(mutual) else 0.0


def rotation_scores(name: str) -> tuple[float, float]:
    """(precision, chance precision) of a shipped model on the rot90 pair."""
    img0, img1 = read_image(PAIR / "1.png"), read_image(PAIR / "2.png")
    detector = DoGDetector(max_keypoints=512)
    desc = load_descriptor(name, "cpu")
    k0, k1 = detector.detect(img0), detector.detect(img1)
    d0, d1 = desc.describe(img0, k0), desc.describe(img1, k1)
    rng = np.random.default_rng(0)
    chance = np.mean(
        [_precision(d0, d1[rng.permutation(len(d1))], k0.xy, k1.xy) for _ in range(20)]
    )
    return _precision(d0, d1, k0.xy, k1.xy), float(chance)


def test_every_shipped_model_is_in_the_manifest() -> None:
    manifest = read_manifest(weights_dir())
    assert [n for n in SHIPPED if n not in manifest] == []


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_model_matches_a_90_degree_rotation(name: str) -> None:
    precision, chance = rotation_scores(name)
    assert precision >= MIN_PRECISION[name], f"{name}: precision {precision:.3f}"
    assert precision >= 10 * chance, f"{name}: {precision:.3f} vs chance {chance:.4f}"
