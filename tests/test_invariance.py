"""The paper's theory, for any weights (here seeded random ones).

Lemma 1: rotating the image by 90 degrees shifts its group features by two rotation
steps (45 degrees each), scaling it by 1/2 shifts them by one scale step.
Proposition 1: with ``gift-r`` (full circle, circular padding) the descriptor of a point
is the same in the image rotated by 90, 180 or 270 degrees.

Tolerances are a few times the errors measured on 4 seeds x 200 points (96x128
textures); docs/performance.md lists them. The remaining errors come from OpenCV's
fixed-point bilinear interpolation in the 45-degree warps (one gray level at most) and,
for scale, from the reference's anti-aliasing: level i is the full-resolution image
blurred i times with sigma 1.5 px, which is not the same as blurring the half-size
image (sigma 1.5 half-size px) i - 1 times.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from conftest import describe, make_texture, rotate_clockwise

from giftcli.model.group_features import compute_group_features
from giftcli.model.group_sampling import BLUR_KERNEL, BLUR_SIGMA, group_affine
from giftcli.model.weights import load_model

CPU = torch.device("cpu")

ROTATION_FEATURE_TOL = 3e-3
"""Max abs error of group features after a 90-degree rotation; measured 7.2e-4."""
DESCRIPTOR_TOL = 1e-4
"""Max L2 distance of gift-r descriptors (unit vectors) after 90/180/270; measured 2.1e-5."""
SCALE_MEAN_TOL = 0.25
"""Mean L2 distance of the 32-d group features after a 1/2 scaling; measured 0.10-0.11."""
SCALE_MAX_TOL = 0.8
"""Max of that distance; measured 0.33-0.42 (a wrong shift gives 0.9 on average)."""


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return make_texture(96, 128, seed=0)


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return np.random.default_rng(0).uniform([0, 0], [127, 95], (200, 2))


def test_rotate_clockwise_moves_content_with_points(image):
    pts = np.array([[0, 0], [127, 0], [5, 90]])
    for k in (1, 2, 3):
        rotated, moved = rotate_clockwise(image, pts, k)
        mi = moved.astype(int)
        np.testing.assert_array_equal(rotated[mi[:, 1], mi[:, 0]], image[pts[:, 1], pts[:, 0]])


@pytest.mark.parametrize("name", ["gift", "gift-r"])
def test_rotation_shifts_group_features(name, random_weights_dir, image, points):
    """Lemma 1 for rotation: element r of the rotated image is element r + 2 of the original."""
    model, _ = load_model(name, directory=random_weights_dir)
    grid = model.grid
    feats = compute_group_features(model.extractor, image, points, grid, CPU)
    for k in (1, 2, 3):
        step = 2 * k
        rotated = compute_group_features(
            model.extractor, *rotate_clockwise(image, points, k), grid, CPU
        )
        if grid.cyclic:
            expected, got = torch.roll(feats, -step, dims=3), rotated
        elif step < grid.num_rotations:  # on -90..90 only the overlap can be compared
            expected, got = feats[..., step:], rotated[..., : grid.num_rotations - step]
        else:
            continue
        assert (got - expected).abs().max() < ROTATION_FEATURE_TOL
        # The unshifted features are far apart, so the check above is not vacuous.
        assert (got - feats[..., : got.shape[-1]]).abs().mean() > 10 * ROTATION_FEATURE_TOL


def test_scaling_shifts_group_features(random_weights_dir, image, points):
    """Lemma 1 for scale: level s of the half-size image is level s + 1 of the original."""
    model, _ = load_model("gift", directory=random_weights_dir)
    grid = model.grid
    h, w = image.shape[:2]
    # Scaled by 1/2 the way group sampling does it: blurred once, then warped at s = 1/2.
    affine, size = group_affine(w, h, 0.5, 0.0)
    blurred = cv2.GaussianBlur(image, BLUR_KERNEL, BLUR_SIGMA)
    half = cv2.warpAffine(blurred, affine, size, flags=cv2.INTER_LINEAR)
    feats = compute_group_features(model.extractor, image, points, grid, CPU)
    half_feats = compute_group_features(model.extractor, half, (points + 0.5) / 2 - 0.5, grid, CPU)
    dist = (half_feats[:, :, :-1] - feats[:, :, 1:]).norm(dim=1)  # (N, S-1, R)
    unshifted = (half_feats[:, :, :-1] - feats[:, :, :-1]).norm(dim=1)
    # Half-size level 0 is the very image of level 1 at 0 and +-90 degrees: exact.
    assert dist[:, 0, ::2].max() < 1e-5
    assert dist.mean() < SCALE_MEAN_TOL
    assert dist.max() < SCALE_MAX_TOL
    assert unshifted.mean() > 3 * SCALE_MEAN_TOL


def test_gift_r_descriptor_rotation_invariant(random_weights_dir, image, points):
    """Proposition 1: gift-r descriptors survive 90/180/270-degree rotations."""
    model, _ = load_model("gift-r", directory=random_weights_dir)
    desc = describe(model, image, points)
    for k in (1, 2, 3):
        rotated = describe(model, *rotate_clockwise(image, points, k))
        assert np.linalg.norm(rotated - desc, axis=1).max() < DESCRIPTOR_TOL


def test_gift_descriptor_only_approximately_invariant(random_weights_dir, image, points):
    """Half-circle gift with zero padding is not exactly invariant: what gift-r fixes."""
    model, _ = load_model("gift", directory=random_weights_dir)
    desc = describe(model, image, points)
    rotated = describe(model, *rotate_clockwise(image, points, 1))
    assert np.linalg.norm(rotated - desc, axis=1).max() > 100 * DESCRIPTOR_TOL
