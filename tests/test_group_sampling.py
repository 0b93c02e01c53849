"""Group sampling: warp geometry, output sizes, exact 90-degree warps, cumulative blur."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import blob_image

from giftcli.model.group_sampling import (
    BLUR_KERNEL,
    BLUR_SIGMA,
    BORDER_VALUE,
    GIFT_GRID,
    GIFT_R_GRID,
    GroupGrid,
    group_affine,
    warp_group,
    warp_points,
)

CENTROID_TOL_PX = 0.05
"""Blob centroid vs warped point, in warped-image pixels; measured <= 0.011 (sigma 10 blob).
A half-pixel convention slip moves it by (1 - s) / 2 px, 0.25 px at s = 1/2."""


def gray_blob(height: int, width: int, centre: tuple[float, float], sigma: float) -> np.ndarray:
    """A bright Gaussian blob at a sub-pixel ``centre`` (x, y) on the border's gray 127."""
    return blob_image(np.array([centre]), (width, height), sigma) // 2 + BORDER_VALUE


def blob_centroid(image: np.ndarray) -> np.ndarray:
    """Intensity-weighted (x, y) centroid of the content above the gray 127 background."""
    weight = image[:, :, 0].astype(np.float64) - BORDER_VALUE
    y, x = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(weight * x).sum(), (weight * y).sum()]) / weight.sum()


def test_grids():
    assert GIFT_GRID.scales == (1.0, 0.5, 0.25, 0.125, 0.0625)
    assert GIFT_GRID.rotations_deg == (-90.0, -45.0, 0.0, 45.0, 90.0)
    assert (GIFT_GRID.size, GIFT_GRID.cyclic) == (25, False)
    assert GIFT_R_GRID.rotations_deg == (-180.0, -135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0)
    assert (GIFT_R_GRID.size, GIFT_R_GRID.cyclic) == (40, True)
    assert GroupGrid.from_dict(GIFT_R_GRID.to_dict()) == GIFT_R_GRID


@pytest.mark.parametrize(
    "kwargs",
    [
        {"num_scales": 0},
        {"rotations_deg": ()},
        {"scale_step": 1.5},
        {"rotations_deg": (0.0, 45.0, 90.0), "cyclic": True},
    ],
)
def test_grid_exception(kwargs):
    with pytest.raises(ValueError):
        GroupGrid(**kwargs)


def test_output_sizes_are_bounding_boxes():
    # Sizes of the reference implementation for a 480x360 input (w, h).
    expected = {
        (1.0, 0.0): (480, 360),
        (1.0, 90.0): (360, 480),
        (1.0, -45.0): (594, 594),
        (0.0625, 90.0): (22, 30),
        (0.0625, 45.0): (37, 37),
        (0.0625, 0.0): (30, 22),
    }
    for (scale, angle), size in expected.items():
        assert group_affine(480, 360, scale, angle)[1] == size
    warps = warp_group(np.zeros((360, 480, 3), np.uint8), np.zeros((0, 2)), GIFT_GRID)
    area = sum(im.shape[0] * im.shape[1] for im in warps.images)
    assert area / (480 * 360) == pytest.approx(9.43, abs=0.01)


@pytest.mark.parametrize("grid", [GIFT_GRID, GIFT_R_GRID], ids=["gift", "gift-r"])
def test_point_and_content_agree(grid):
    """In every warp, the blob's centroid is where the blob centre's point was warped to."""
    for centre in ((100.3, 77.8), (150.71, 90.42)):
        image = gray_blob(192, 256, centre, sigma=10.0)
        warps = warp_group(image, np.array([centre]), grid)
        assert len(warps.images) == grid.size
        for img, affine, pts in zip(warps.images, warps.affines, warps.points, strict=True):
            np.testing.assert_allclose(pts, warp_points(affine, np.array([centre])))
            assert np.abs(blob_centroid(img) - pts[0]).max() < CENTROID_TOL_PX


def test_nothing_cropped_border_gray():
    """The whole image lands inside every warp; what is outside it is gray 127."""
    image = np.full((48, 64, 3), 255, np.uint8)
    warps = warp_group(image, np.zeros((0, 2)), GIFT_R_GRID)
    for k, img in enumerate(warps.images):
        scale, angle = GIFT_R_GRID.scales[k // 8], GIFT_R_GRID.rotations_deg[k % 8]
        bright = (img[:, :, 0].astype(float) - BORDER_VALUE) / (255 - BORDER_VALUE)
        if angle % 90 == 0:
            assert bright.sum() == 48 * 64 * scale**2
        else:  # bilinear resampling of the slanted edges: +-8% at 5x5 px
            assert bright.sum() == pytest.approx(48 * 64 * scale**2, rel=0.1)
            if scale >= 0.25:
                assert (img[[0, 0, -1, -1], [0, -1, 0, -1]] == BORDER_VALUE).all()


def test_rot90_warps_are_exact_permutations(texture):
    h, w = texture.shape[:2]
    warps = warp_group(texture, np.zeros((0, 2)), GIFT_R_GRID)
    by_angle = dict(zip(GIFT_R_GRID.rotations_deg, warps.images[:8], strict=True))
    np.testing.assert_array_equal(by_angle[0.0], texture)
    np.testing.assert_array_equal(by_angle[90.0], np.rot90(texture, -1))  # clockwise
    np.testing.assert_array_equal(by_angle[-90.0], np.rot90(texture, 1))
    np.testing.assert_array_equal(by_angle[-180.0], np.rot90(texture, 2))
    # Integer pixels move to integer pixels carrying their value: (x, y) -> (h-1-y, x).
    affine = group_affine(w, h, 1.0, 90.0)[0]
    xy = np.array([[0, 0], [w - 1, 0], [17, 33], [w - 1, h - 1]], float)
    moved = warp_points(affine, xy)
    np.testing.assert_array_equal(moved, np.stack([h - 1 - xy[:, 1], xy[:, 0]], 1))
    mi = moved.astype(int)
    xi = xy.astype(int)
    np.testing.assert_array_equal(by_angle[90.0][mi[:, 1], mi[:, 0]], texture[xi[:, 1], xi[:, 0]])


def test_warps_of_rotated_image_are_shifted_warps(texture):
    """warp(rot90(I), theta) == warp(I, theta + 90), to one gray level at 45 degrees."""
    warps = warp_group(texture, np.zeros((0, 2)), GIFT_R_GRID)
    rotated = warp_group(np.ascontiguousarray(np.rot90(texture, -1)), np.zeros((0, 2)), GIFT_R_GRID)
    for si in range(GIFT_R_GRID.num_scales):
        for ri in range(8):
            a = rotated.images[si * 8 + ri].astype(int)
            b = warps.images[si * 8 + (ri + 2) % 8].astype(int)
            assert a.shape == b.shape
            tol = 0 if ri % 2 == 0 else 1
            assert np.abs(a - b).max() <= tol


def test_blur_is_cumulative(texture):
    """Level i is the full-resolution image blurred i times (5x5, sigma 1.5), then warped."""
    h, w = texture.shape[:2]
    warps = warp_group(texture, np.zeros((0, 2)), GIFT_GRID)
    blurred = texture
    for si, scale in enumerate(GIFT_GRID.scales):
        if si > 0:
            blurred = cv2.GaussianBlur(blurred, BLUR_KERNEL, BLUR_SIGMA)
        affine, size = group_affine(w, h, scale, 0.0)
        expected = cv2.warpAffine(blurred, affine, size, flags=cv2.INTER_LINEAR)
        np.testing.assert_array_equal(warps.images[si * 5 + 2], expected)
    # One blur for every level would give another level 2.
    once = cv2.GaussianBlur(texture, BLUR_KERNEL, BLUR_SIGMA)
    affine, size = group_affine(w, h, 0.25, 0.0)
    assert not np.array_equal(warps.images[12], cv2.warpAffine(once, affine, size))


def test_area_blur_matches_a_photo_taken_at_that_scale(texture):
    """With ``blur="area"`` every level of a half-octave pyramid is about the image
    resized by ``cv2.INTER_AREA`` (a photo at that scale: measured 0.5-1.8 gray levels
    off on average at 1/1.4 .. 1/4); the cumulative blur of the reference is 3.9-5.3 off,
    and level 0 stays the image itself."""
    area, cumulative = (
        warp_group(texture, np.zeros((0, 2)), GroupGrid(7, 0.7071, (0.0,), blur=b))
        for b in ("area", "cumulative")
    )
    np.testing.assert_array_equal(area.images[0], texture)
    for level in (1, 2, 4):
        size = area.images[level].shape[1::-1]
        photo = cv2.resize(texture, size, interpolation=cv2.INTER_AREA).astype(float)
        off = [np.abs(x.images[level].astype(float) - photo).mean() for x in (area, cumulative)]
        assert off[0] < 2.0 and off[0] < 0.6 * off[1], (level, off)
    assert GroupGrid.from_dict(GroupGrid(blur="area").to_dict()).blur == "area"
    assert "blur" not in GIFT_GRID.to_dict()  # older manifests read as they were
    with pytest.raises(ValueError, match="unknown blur"):
        GroupGrid(blur="box")


def test_keypoints_not_rounded(texture):
    kp = np.array([[10.25, 20.75], [100.1, 3.3]])
    warps = warp_group(texture, kp, GIFT_GRID)
    np.testing.assert_allclose(warps.points[2], kp)  # identity element
    np.testing.assert_allclose(warps.points[7], (kp + 0.5) / 2 - 0.5)  # scale 1/2, 0 deg


def test_warp_exception():
    with pytest.raises(ValueError, match="uint8"):
        warp_group(np.zeros((8, 8, 3), np.float32), np.zeros((0, 2)), GIFT_GRID)
    with pytest.raises(ValueError, match="uint8"):
        warp_group(np.zeros((8, 8), np.uint8), np.zeros((0, 2)), GIFT_GRID)
