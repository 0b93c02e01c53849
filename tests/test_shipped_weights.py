"""Every shipped model loads through the manifest and is tested on a real 90-degree rotation.

tests/data/rot90 holds a 320x240 crop of OpenCV's sample ``home.jpg`` (an evaluation
image, never trained on) and the same crop turned 90 degrees clockwise with lower
contrast and sensor noise, plus the exact homography ``H_1_2``.

The score is the precision at 3 px of mutual nearest-neighbour matches between the
512 strongest DoG keypoints of each image. Chance is measured, not assumed: the same
matching with image 2's descriptors shuffled among its keypoints. ``gift-s``, which reads
``gift-dw``'s weights upright, is tested on a 2x upright zoom of the same crop instead.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from giftcli.data.synthetic_views import project_points
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import read_image
from giftcli.model.weights import load_xfeat_state, read_manifest, weights_dir

PAIR = Path(__file__).parent / "data" / "rot90"
SHIPPED = ("gift", "gift-dw", "gift-r", "gift-xf", "gift-xf-s", "gift-xf-lite", "vcnn")
MIN_PRECISION = {
    "gift-dw": 0.92,
    "gift-r": 0.92,
    "gift-xf": 0.92,
    "gift-xf-fast": 0.92,
    "gift-xf-lite": 0.92,
    "gift": 0.43,
    "vcnn": 0.04,
}
"""Each model must reach this precision and ten times the measured chance level: a few
points under what the shipped weights measure (fp32, Intel Xeon Ice Lake: gift-dw 0.966,
gift-r 0.965, gift-xf 0.967, gift-xf-fast 0.969 (AMD EPYC Zen 3) and gift-xf-lite 0.966
(AMD EPYC Zen 5), gift 0.471, vcnn 0.062; bf16 within a point of these), so that a
``gift-dw``, ``gift-r``, ``gift-xf``, ``gift-xf-fast`` or ``gift-xf-lite`` that lost its
rotation invariance fails."""


def _precision(
    d0: np.ndarray, d1: np.ndarray, xy0: np.ndarray, xy1: np.ndarray, H: np.ndarray
) -> float:
    sim = d0 @ d1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    mutual = np.flatnonzero(nn10[nn01] == np.arange(len(d0)))
    err = np.linalg.norm(project_points(H, xy0[mutual]) - xy1[nn01[mutual]], axis=1)
    return float((err < 3).mean()) if len(mutual) else 0.0


def pair_scores(
    name: str, img0: np.ndarray, img1: np.ndarray, H: np.ndarray
) -> tuple[float, float]:
    """(precision, chance precision) of a shipped model on a pair related by ``H``."""
    detector = DoGDetector(max_keypoints=512)
    desc = load_descriptor(name, "cpu")
    k0, k1 = detector.detect(img0), detector.detect(img1)
    d0, d1 = desc.describe(img0, k0), desc.describe(img1, k1)
    rng = np.random.default_rng(0)
    chance = np.mean(
        [_precision(d0, d1[rng.permutation(len(d1))], k0.xy, k1.xy, H) for _ in range(20)]
    )
    return _precision(d0, d1, k0.xy, k1.xy, H), float(chance)


def rotation_scores(name: str) -> tuple[float, float]:
    """(precision, chance precision) of a shipped model on the rot90 pair."""
    img0, img1 = read_image(PAIR / "1.png"), read_image(PAIR / "2.png")
    return pair_scores(name, img0, img1, np.loadtxt(PAIR / "H_1_2"))


def zoom_scores(name: str) -> tuple[float, float]:
    """(precision, chance precision) on a 2x upright zoom into the centre of rot90's 1.png."""
    img0 = read_image(PAIR / "1.png")
    H = np.array([[2.0, 0, -160], [0, 2, -120], [0, 0, 1]])
    img1 = cv2.warpPerspective(img0, H, (img0.shape[1], img0.shape[0]), flags=cv2.INTER_LINEAR)
    return pair_scores(name, img0, img1, H)


def test_every_shipped_model_is_in_the_manifest() -> None:
    manifest = read_manifest(weights_dir())
    assert [n for n in SHIPPED if n not in manifest] == []


@pytest.mark.parametrize("name", sorted(MIN_PRECISION))
def test_shipped_model_matches_a_90_degree_rotation(name: str) -> None:
    precision, chance = rotation_scores(name)
    assert precision >= MIN_PRECISION[name], f"{name}: precision {precision:.3f}"
    assert precision >= 10 * chance, f"{name}: {precision:.3f} vs chance {chance:.4f}"


def test_gift_s_reads_the_gift_dw_weights_upright() -> None:
    """``gift-s`` is ``gift-dw``'s file with the scale window alone: the same sha256, no
    orientation read, and better than the fixed windows of ``gift`` under a 2x zoom
    (measured as above: 0.521 against 0.342; bf16: 0.510 against 0.347)."""
    upright, dw = load_descriptor("gift-s", "cpu"), load_descriptor("gift-dw", "cpu")
    assert upright.sha256 == dw.sha256
    assert upright.model.settings.window.mode == "scale" and not upright.uses_orientation
    precision, chance = zoom_scores("gift-s")
    assert precision >= 0.47 and precision >= 10 * chance, f"{precision:.3f} vs {chance:.4f}"
    assert precision > zoom_scores("gift")[0] + 0.12


def test_gift_xf_matches_a_2x_zoom_that_xfeat_misses() -> None:
    """``gift-xf``'s keypoint patches carry XFeat's features across a 2x zoom (measured
    as above, fp32, AMD EPYC Zen 3: ``gift-xf-s`` 0.537, ``gift-xf-fast`` 0.553,
    ``gift-xf`` 0.477, ``xfeat`` 0.235, and ``gift-xf-lite`` 0.563 (AMD EPYC Zen 5);
    read on whole-image warps alone, the upright reading had 0.092)."""
    xfeat = zoom_scores("xfeat")[0]
    for name in ("gift-xf-s", "gift-xf-fast", "gift-xf-lite", "gift-xf"):
        precision, chance = zoom_scores(name)
        assert precision >= 0.43 and precision >= 10 * chance, f"{name}: {precision:.3f}"
        assert precision > xfeat + 0.15, f"{name}: {precision:.3f} vs xfeat's {xfeat:.3f}"


def test_gift_xf_s_carries_gift_xf_group_cnns_and_a_distilled_patch_block() -> None:
    """``gift-xf-s``'s file holds ``gift-xf``'s group CNNs unchanged (its stage 2 started
    from them and ran no steps) and a patch block that distillation moved off XFeat's
    (its last layer by 3.4 % of its norm, the two convolutions by 12-15 %)."""
    folder = weights_dir()
    upright = torch.load(folder / "gift-xf-s.pt", weights_only=True)
    rotated = torch.load(folder / "gift-xf.pt", weights_only=True)
    assert rotated and all(torch.equal(upright[k], v) for k, v in rotated.items())
    fusion = "block_fusion.2.weight"
    published = load_xfeat_state()[0][fusion]
    moved = (upright[f"patch_extractor.net.{fusion}"] - published).norm() / published.norm()
    assert moved > 0.01, float(moved)
