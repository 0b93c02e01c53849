"""Posed scenes: per-view camera roll, and a written scene that reads back as its cameras."""

from __future__ import annotations

import numpy as np
from conftest import make_texture

from giftcli.evaluation.ground_truth import load_ground_truth
from giftcli.evaluation.plane_scenes import orbit_cameras, room_corner_quads, write_posed_scene


def test_rolls_turn_each_camera_about_its_optical_axis():
    upright = orbit_cameras(3, 320, 240, 260.0)
    rolled = orbit_cameras(3, 320, 240, 260.0, rolls_deg=[0.0, 90.0, 225.0])
    for a, b, roll in zip(upright, rolled, (0.0, 90.0, 225.0), strict=True):
        c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
        np.testing.assert_allclose(b.R, np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ a.R)
        np.testing.assert_allclose(b.R.T @ b.t, a.R.T @ a.t, atol=1e-12)  # same centre


def test_written_scene_reads_back_as_its_cameras(tmp_path):
    quads = room_corner_quads([make_texture(120, 160, seed) for seed in range(4)])
    cameras = orbit_cameras(3, 160, 120, 130.0, extension=".jpg", rolls_deg=[0, 135, 270])
    write_posed_scene(quads, cameras, tmp_path / "scene", noise_sigma=1.0)
    image_dir, posed = load_ground_truth(tmp_path / "scene")
    assert sorted(p.name for p in image_dir.iterdir()) == [c.name for c in cameras]
    for camera in cameras:
        np.testing.assert_allclose(posed[camera.name].R, camera.R, atol=1e-9)
        np.testing.assert_allclose(posed[camera.name].t, camera.t, atol=1e-9)
        np.testing.assert_allclose(
            posed[camera.name].calibration_matrix(), camera.calibration_matrix()
        )
