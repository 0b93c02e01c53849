"""Match and keypoint pictures: colours where the matches are, PNG round trip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from giftcli.evaluation.pictures import (
    INLIER_RGB,
    LABEL_HEIGHT,
    OUTLIER_RGB,
    draw_keypoints,
    draw_matches,
)
from giftcli.io.images import write_png


def near(pixel: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> bool:
    return bool(np.abs(pixel.astype(int) - colour).max() <= tol)


def test_match_picture_colours_inliers_green_and_outliers_red():
    image0 = np.full((60, 80, 3), 128, np.uint8)
    image1 = np.full((50, 70, 3), 128, np.uint8)
    k0 = np.array([[10.0, 10.0], [10.0, 40.0]])
    k1 = np.array([[60.0, 10.0], [60.0, 40.0]])
    picture = draw_matches(image0, image1, k0, k1, np.array([True, False]), gap=10)
    assert picture.shape == (60, 80 + 10 + 70, 3) and picture.dtype == np.uint8
    # Horizontal lines from (10, y) to (80 + 10 + 60, y): their middle pixels.
    assert near(picture[10, 80], INLIER_RGB)
    assert near(picture[40, 80], OUTLIER_RGB)
    assert near(picture[10, 150], INLIER_RGB)  # the endpoint dot in image 1
    assert near(picture[25, 40], (128, 128, 128))  # away from every line
    assert near(picture[55, 120], (255, 255, 255))  # padding below the shorter image
    all_in = draw_matches(image0, image1, k0, k1)
    assert near(all_in[40, 80], INLIER_RGB)


def test_match_picture_can_thin_out_and_checks_its_input():
    image = np.zeros((40, 40, 3), np.uint8)
    k = np.stack([np.full(30, 20.0), np.linspace(1, 38, 30)], 1)
    thin = draw_matches(image, image, k, k, max_matches=3)
    drawn_rows = np.flatnonzero((thin[:, 45] != 255).any(axis=1))  # lines across the gap
    assert 0 < len(drawn_rows) <= 3 * 3  # 3 anti-aliased lines, a few px each
    with pytest.raises(ValueError, match="3 matched keypoints in image 0 but 2"):
        draw_matches(image, image, k[:3], k[:2])
    with pytest.raises(ValueError, match="inlier mask"):
        draw_matches(image, image, k, k, np.ones(4, bool))


def test_keypoint_picture_rings_each_keypoint_and_leaves_the_input_alone():
    image = np.zeros((50, 50, 3), np.uint8)
    picture = draw_keypoints(image, np.array([[20.0, 25.0]]), colour=(0, 0, 255))
    assert image.max() == 0
    assert near(picture[25, 23], (0, 0, 255), tol=120)  # on the 3 px ring
    assert picture[25, 20].max() == 0  # its centre stays free
    assert picture[5, 5].max() == 0


def test_png_round_trip_keeps_rgb_order(tmp_path):
    image = np.zeros((4, 5, 3), np.uint8)
    image[..., 0] = 200  # red in RGB
    path = tmp_path / "red.png"
    write_png(path, image)
    back = cv2.imread(str(path))  # BGR
    assert back.shape == (4, 5, 3) and (back[..., 2] == 200).all() and back[..., 0].max() == 0


def test_label_is_a_band_above_the_pair():
    image = np.zeros((40, 60, 3), np.uint8)
    k = np.array([[10.0, 10.0]])
    plain = draw_matches(image, image, k, k)
    labelled = draw_matches(image, image, k, k, label="gift-xf: 1 inlier")
    assert labelled.shape == (plain.shape[0] + LABEL_HEIGHT, plain.shape[1], 3)
    np.testing.assert_array_equal(labelled[LABEL_HEIGHT:], plain)
    band = labelled[:LABEL_HEIGHT]
    assert (band == 0).all(axis=2).any() and (band == 255).all(axis=2).mean() > 0.8
