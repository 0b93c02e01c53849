"""Keypoint detectors: DoG sub-pixel accuracy, strongest-N, grid layout, empty results."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import blob_image

from giftcli.features.detectors import DoGDetector, GridDetector, make_detector
from giftcli.types import Keypoints

DOG_TOL_PX = 0.1
"""Blob centre error; measured <= 0.03 px (0.25 px without ``enable_precise_upscale``)."""


def assert_well_formed(kps: Keypoints) -> None:
    n = len(kps)
    assert kps.xy.shape == (n, 2) and kps.xy.dtype == np.float32
    for array, dtype in zip(
        kps.arrays()[1:], (np.float32, np.float32, np.float32, np.int32), strict=True
    ):
        assert array.shape == (n,) and array.dtype == dtype


def test_dog_finds_blob_centres_sub_pixel():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid([40.0, 90.0, 140.0, 190.0], [40.0, 100.0]), -1).reshape(-1, 2)
    centres = grid + rng.uniform(0, 1, grid.shape)
    image = blob_image(centres, (232, 144), sigma=3.0)
    kps = DoGDetector(max_keypoints=0).detect(image)
    assert_well_formed(kps)
    for centre in centres:
        assert np.linalg.norm(kps.xy - centre, axis=1).min() < DOG_TOL_PX


def test_dog_keeps_the_strongest(texture):
    everything = DoGDetector(max_keypoints=0).detect(texture)
    strongest = DoGDetector(max_keypoints=20).detect(texture)
    assert len(everything) > 40 and len(strongest) == 20
    assert np.all(np.diff(everything.scores) <= 0)  # strongest first
    np.testing.assert_array_equal(strongest.scores, everything.scores[:20])
    np.testing.assert_array_equal(strongest.xy, everything.xy[:20])


@pytest.mark.parametrize("size", [(48, 64), (51, 67)])
def test_grid_layout(size):
    h, w = size
    kps = GridDetector(step=8).detect(np.zeros((h, w, 3), np.uint8))
    assert_well_formed(kps)
    xs, ys = np.unique(kps.xy[:, 0]), np.unique(kps.xy[:, 1])
    # Centres of the full 8x8 cells: pixels 0..7 have their centre at 3.5.
    np.testing.assert_array_equal(xs, 3.5 + 8 * np.arange(w // 8))
    np.testing.assert_array_equal(ys, 3.5 + 8 * np.arange(h // 8))
    assert len(kps) == len(xs) * len(ys)
    assert (kps.angles == 0).all()


def test_blank_image_gives_empty_keypoints():
    kps = DoGDetector().detect(np.full((64, 80, 3), 90, np.uint8))
    assert len(kps) == 0
    assert_well_formed(kps)
    assert kps.to_cv() == []
    assert_well_formed(Keypoints.from_cv([]))


def test_keypoints_cv_round_trip(texture):
    kps = DoGDetector(max_keypoints=30).detect(texture)
    back = Keypoints.from_cv(kps.to_cv())
    for a, b in zip(kps.arrays(), back.arrays(), strict=True):
        np.testing.assert_array_equal(a, b)


def test_make_detector_builds_from_the_registry_with_every_setting_in_its_config():
    dog = make_detector("dog", max_keypoints=100, grid_step=4)  # grid_step: not DoG's
    assert isinstance(dog, DoGDetector)
    assert dog.config() == {
        "name": "dog",
        "max_keypoints": 100,
        "contrast_threshold": 0.01,
        "one_per_location": False,
    }
    grid = make_detector("grid", grid_step=4, max_keypoints=100)
    assert isinstance(grid, GridDetector)
    assert grid.config() == {"name": "grid", "grid_step": 4, "grid_size": 16.0}
    # a changed contrast threshold or grid size is a changed setting (provenance)
    assert make_detector("dog", contrast_threshold=0.04).config() != DoGDetector().config()
    assert make_detector("grid", grid_size=8.0).config() != GridDetector().config()
    assert (
        make_detector("grid", grid_size=8.0).detect(np.zeros((32, 32, 3), np.uint8)).sizes[0] == 8
    )
    with pytest.raises(ValueError, match=r"unknown detector 'harris'.*\['dog', 'grid', 'xfeat'\]"):
        make_detector("harris")
    with pytest.raises(ValueError, match="grid step"):
        GridDetector(step=0)


def test_dog_one_keypoint_per_location_for_orientation_free_descriptors(texture):
    """OpenCV's DoG repeats a keypoint for each dominant orientation at the same spot;
    ``one_per_location`` keeps the strongest copy, before the keypoint budget."""
    every = DoGDetector(max_keypoints=0).detect(texture)
    _, counts = np.unique(every.xy, axis=0, return_counts=True)
    assert (counts > 1).sum() > 0  # the texture has spots with several orientations
    unique = DoGDetector(max_keypoints=0, one_per_location=True).detect(texture)
    assert len(unique) == len(counts)
    assert len(np.unique(unique.xy, axis=0)) == len(unique)
    np.testing.assert_array_equal(unique.scores, np.sort(unique.scores)[::-1])
    budget = len(counts) // 2
    capped = DoGDetector(max_keypoints=budget, one_per_location=True).detect(texture)
    assert len(capped) == budget and len(np.unique(capped.xy, axis=0)) == budget
    np.testing.assert_array_equal(capped.xy, unique.xy[:budget])
