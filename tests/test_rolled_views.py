"""Rolled views: the warp K Rz K^-1 against a rendering from the rolled camera, and a
sequence written beside its rolled copies with ground truth for both."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from conftest import make_texture

from giftcli.evaluation.ground_truth import load_ground_truth, write_strecha_camera
from giftcli.evaluation.plane_scenes import orbit_cameras, render_view, room_corner_quads
from giftcli.evaluation.pose_metrics import rotation_error_deg
from giftcli.evaluation.rolled_views import (
    roll_image,
    rolled_camera,
    rolled_name,
    write_rolled_sequence,
)


@pytest.mark.parametrize("theta", [37.0, 90.0, 211.0])
def test_rolled_image_is_what_the_rolled_camera_sees(theta):
    quads = room_corner_quads([make_texture(240, 320, seed) for seed in (1, 2, 3, 4)])
    camera = orbit_cameras(1, 320, 240, 260.0)[0]
    upright = render_view(quads, camera)
    rendered = render_view(quads, rolled_camera(camera, theta, "r.png")).astype(np.float64)
    warped = roll_image(upright, camera, theta).astype(np.float64)
    # Compare where the warp has the upright image's pixels (away from the canvas edges).
    inside = roll_image(np.full_like(upright, 255), camera, theta)[..., 0] == 255
    inside = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert inside.mean() > 0.3
    error = np.abs(warped - rendered)[inside]
    assert np.median(error) < 4.0  # of 255: interpolation of a textured rendering
    # A roll by a few more degrees is clearly worse: the check can fail.
    other = roll_image(upright, camera, theta + 3.0).astype(np.float64)
    assert np.median(np.abs(other - rendered)[inside]) > 3 * np.median(error)


def test_rolled_camera_keeps_the_centre_and_turns_about_the_optical_axis():
    camera = orbit_cameras(1, 320, 240, 260.0)[0]
    rolled = rolled_camera(camera, 120.0, "x.png")
    np.testing.assert_allclose(rolled.center, camera.center, atol=1e-12)
    assert rotation_error_deg(camera.R, rolled.R) == pytest.approx(120.0)
    np.testing.assert_allclose(rolled.R[2], camera.R[2], atol=1e-12)  # same viewing direction
    assert rolled_name("0003.jpg") == "0003-rolled.jpg"


def test_a_sequence_is_written_beside_its_rolled_copies(posed_scene, tmp_path):
    # The public release's layout: images/ beside gt_dense_cameras/.
    _, cameras = load_ground_truth(posed_scene)
    sequence = tmp_path / "seq"
    shutil.copytree(posed_scene / "images", sequence / "images")
    (sequence / "gt_dense_cameras").mkdir()
    for cam in cameras.values():
        write_strecha_camera(sequence / "gt_dense_cameras" / f"{cam.name}.camera", cam)
    out = tmp_path / "rolled"
    upright, rolled = write_rolled_sequence(sequence, out, seed=3)
    names = sorted(cameras)
    assert upright == [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    assert rolled == [(a, rolled_name(b)) for a, b in upright]
    image_dir, truth = load_ground_truth(out)
    assert sorted(truth) == sorted([*names, *map(rolled_name, names)])
    angles = [rotation_error_deg(truth[n].R, truth[rolled_name(n)].R) for n in names]
    assert len(set(np.round(angles, 3))) == len(names)  # each image its own angle
    first = (image_dir / rolled_name(names[0])).read_bytes()
    assert write_rolled_sequence(sequence, out, seed=3) == (upright, rolled)
    assert (image_dir / rolled_name(names[0])).read_bytes() == first  # kept, not remade
    assert (image_dir / names[0]).resolve() == (sequence / "images" / names[0]).resolve()
