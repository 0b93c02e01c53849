"""Synthetic pairs: the homographies move image content exactly where they say."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import blob_image, centroid_near, make_texture

from giftcli.data.synthetic_views import (
    ER_MAX_DEG,
    HomographyConfig,
    crop_to_size,
    project_points,
    rotation_homography,
    sample_homography,
    sample_split_homography,
    synthesize_view,
    warp_homography,
)

SIZE = (480, 360)


def angle_deg(H: np.ndarray) -> float:
    return float(np.rad2deg(np.arctan2(H[1, 0], H[0, 0])))


def scale_of(H: np.ndarray) -> float:
    return float(np.sqrt(abs(np.linalg.det(H[:2, :2]))))


@pytest.mark.parametrize("split", ["view", "es", "er"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_feature_warp_agrees_with_projected_points(split: str, seed: int) -> None:
    """A blob at p in image 0 appears at project_points(H, p) in the generated view."""
    rng = np.random.default_rng(100 + seed)
    grid = np.stack(np.meshgrid(np.arange(60, 421, 60), np.arange(60, 301, 60)), -1)
    points = grid.reshape(-1, 2) + rng.uniform(-0.5, 0.5, (grid.size // 2, 2))
    sigma = 2.5
    image1, H = synthesize_view(split, blob_image(points, sigma=sigma), np.random.default_rng(seed))
    projected = project_points(H, points)
    # a blob's size changes by the local scale: size the window to hold it whole
    scale = scale_of(H)
    radius = max(3, int(np.ceil(3.5 * sigma * scale)))
    lo, hi = radius + 1, np.array(SIZE) - radius - 2
    inside = np.all((projected > lo) & (projected < hi), axis=1)
    assert inside.sum() >= 1, "the test needs at least one blob inside the view"
    tol = 0.2 if scale > 0.5 else 0.5  # x0.25 zoom-out samples blobs at 4 px steps
    for p in projected[inside]:
        assert np.linalg.norm(centroid_near(image1, p, radius) - p) < tol


def test_illum_keeps_geometry_and_changes_light() -> None:
    image = make_texture(360, 480, seed=3)
    view, H = synthesize_view("illum", image, np.random.default_rng(0))
    np.testing.assert_array_equal(H, np.eye(3))
    assert view.shape == image.shape and view.dtype == np.uint8
    assert np.abs(view.astype(int) - image.astype(int)).mean() > 5
    # same structure: gradients still line up
    g0 = cv2.Laplacian(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32), -1)
    g1 = cv2.Laplacian(cv2.cvtColor(view, cv2.COLOR_RGB2GRAY).astype(np.float32), -1)
    assert np.corrcoef(g0.ravel(), g1.ravel())[0, 1] > 0.7


def test_rotation_sense_matches_group_warps() -> None:
    """A positive angle turns content clockwise on screen: +x goes to +y."""
    H = rotation_homography(90, SIZE)
    centre = (np.array(SIZE) - 1) / 2
    right_of_centre = centre + [50, 0]
    np.testing.assert_allclose(project_points(H, right_of_centre)[0], centre + [0, 50], atol=1e-9)
    # about the pixel-area centre: a half turn maps the pixel grid onto itself
    w, h = SIZE
    half_turn = project_points(rotation_homography(180, SIZE), [[0, 0], [w - 1, 0]])
    np.testing.assert_allclose(half_turn, [[w - 1, h - 1], [0, h - 1]], atol=1e-9)
    image = make_texture(h, w, seed=5)
    np.testing.assert_array_equal(
        warp_homography(image, rotation_homography(180, SIZE), SIZE), image[::-1, ::-1]
    )


@pytest.mark.parametrize("er_range", ["code", "paper"])
def test_er_angles_cover_their_range(er_range: str) -> None:
    angles = [
        angle_deg(sample_split_homography("er", SIZE, np.random.default_rng(s), er_range))
        for s in range(300)
    ]
    limit = ER_MAX_DEG[er_range]
    assert max(np.abs(angles)) <= limit + 1e-9
    assert min(angles) < -0.8 * limit and max(angles) > 0.8 * limit
    scales = [
        scale_of(sample_split_homography("er", SIZE, np.random.default_rng(s))) for s in range(5)
    ]
    np.testing.assert_allclose(scales, 1.0)


def test_es_scales_and_coverage() -> None:
    w, h = SIZE
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    zoom_in = zoom_out = 0
    for s in range(200):
        H = sample_split_homography("es", SIZE, np.random.default_rng(s))
        scale = scale_of(H)
        if scale > 1:
            zoom_in += 1
            assert 2**1.5 - 1e-9 <= scale <= 4 + 1e-9
            # image 1 shows only image-0 content: its corners map back inside image 0
            back = project_points(np.linalg.inv(H), corners)
            assert (back >= -0.5 - 1e-6).all() and (back <= [w - 0.5 + 1e-6, h - 0.5 + 1e-6]).all()
        else:
            zoom_out += 1
            assert 0.25 - 1e-9 <= scale <= 2**-1.5 + 1e-9
            # the shrunken image 0 stays inside image 1
            fwd = project_points(H, corners)
            assert (fwd >= -0.5 - 1e-6).all() and (fwd <= [w - 0.5 + 1e-6, h - 0.5 + 1e-6]).all()
    assert zoom_in > 60 and zoom_out > 60


def test_view_homography_without_artifacts_stays_inside() -> None:
    config = HomographyConfig(allow_artifacts=False)
    w, h = SIZE
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    for s in range(50):
        H = sample_homography(np.random.default_rng(s), SIZE, config)
        back = project_points(np.linalg.inv(H), corners)
        assert (back >= -0.5 - 1e-6).all() and (back <= [w - 0.5 + 1e-6, h - 0.5 + 1e-6]).all()


def jacobian(H: np.ndarray, point: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    steps = (np.array([eps, 0.0]), np.array([0.0, eps]))
    diffs = [(project_points(H, point + d) - project_points(H, point - d))[0] for d in steps]
    return np.column_stack(diffs) / (2 * eps)


def local_rotation_deg(H: np.ndarray, point: np.ndarray) -> float:
    """Rotation part (polar decomposition) of H's Jacobian at ``point``."""
    U, _, Vt = np.linalg.svd(jacobian(H, point))
    R = U @ Vt
    return float(np.rad2deg(np.arctan2(R[1, 0], R[0, 0])))


def test_view_homographies_vary_but_stay_moderate() -> None:
    centre = (np.array(SIZE) - 1) / 2
    Hs = [sample_split_homography("view", SIZE, np.random.default_rng(s)) for s in range(200)]
    angles = np.abs([local_rotation_deg(H, centre) for H in Hs])
    # +-30 deg in SuperPoint's unit square (plus shear from the 4:3 aspect and perspective)
    assert angles.max() < 40 and np.median(angles) > 5
    assert len({round(a, 3) for a in angles}) > 100
    assert np.mean([abs(H[2, 0]) + abs(H[2, 1]) > 1e-5 for H in Hs]) > 0.9  # perspective
    scales = [np.sqrt(np.linalg.det(jacobian(H, centre))) for H in Hs]
    assert min(scales) > 0.7 and max(scales) < 2.5


def test_uncovered_area_comes_from_the_background() -> None:
    image = make_texture(360, 480, seed=1)
    background = np.zeros_like(image)
    background[:] = (10, 200, 30)
    rng = np.random.default_rng(0)
    view, H = synthesize_view("er", image, rng, background, er_range="paper")
    if abs(angle_deg(H)) < 10:  # the corners are uncovered only for a real rotation
        pytest.skip("seed drew a small angle")
    np.testing.assert_array_equal(view[0, 0], (10, 200, 30))
    np.testing.assert_array_equal(view[-1, -1], (10, 200, 30))
    centre = view[180, 240]
    assert tuple(centre) != (10, 200, 30)


def test_same_seed_same_pair_other_seed_other_pair() -> None:
    image = make_texture(360, 480, seed=2)
    for split in ("illum", "view", "es", "er"):
        a = synthesize_view(split, image, np.random.default_rng(7))
        b = synthesize_view(split, image, np.random.default_rng(7))
        c = synthesize_view(split, image, np.random.default_rng(8))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert not np.array_equal(a[0], c[0])


def test_unknown_split_and_range_are_errors() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        sample_split_homography("blur", SIZE, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown ER range"):
        sample_split_homography("er", SIZE, np.random.default_rng(0), er_range="wide")


def test_crop_to_size() -> None:
    image = make_texture(500, 1000, seed=4)
    centre = crop_to_size(image, (480, 360))
    assert centre.shape == (360, 480, 3)
    np.testing.assert_array_equal(centre, crop_to_size(image, (480, 360)))
    # centre crop of the largest 4:3 region: 667x500 from x = 166
    expected = cv2.resize(image[:, 166:833], (480, 360), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(centre, expected)
    random_crop = crop_to_size(image, (480, 360), np.random.default_rng(0))
    assert random_crop.shape == (360, 480, 3) and not np.array_equal(random_crop, centre)
