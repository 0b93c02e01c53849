"""The synthetic posed scene renders what its cameras see, and incremental mapping on it
registers every image with the true poses up to a similarity transform."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from conftest import centroid_near

from giftcli.colmap_db import ColmapError, import_colmap
from giftcli.plane_scene import TexturedQuad, look_at, render_view
from giftcli.pose_gt import pinhole, read_colmap_model
from giftcli.reconstruction import ReconstructionError, reconstruct


def test_render_view_puts_texture_points_where_the_camera_projects_them():
    texture = np.zeros((120, 160, 3), np.uint8)
    texels = [(20, 30), (130, 90), (80, 60)]
    for x, y in texels:
        texture[y - 1 : y + 2, x - 1 : x + 2] = 255
    # A tilted 1.6 x 1.2 rectangle: texel (x, y) sits at corner + (x + 0.5) / 160 * side.
    origin = np.array([-0.8, -0.6, 4.0])
    right, down = np.array([1.6, 0.0, 0.4]), np.array([0.0, 1.2, 0.3])
    corners = np.array([origin, origin + right, origin + right + down, origin + down])
    R, t = look_at([0.4, -0.2, 0.0], [0.0, 0.0, 4.0])
    camera = pinhole("a.png", [[300, 0, 160], [0, 310, 120], [0, 0, 1]], R, t, 320, 240)
    image = render_view([TexturedQuad(texture, corners)], camera, background=0, supersample=4)
    K = camera.calibration_matrix()
    for x, y in texels:
        X = origin + (x + 0.5) / 160 * right + (y + 0.5) / 120 * down
        p = K @ (R @ X + t)
        expected = p[:2] / p[2] - 0.5  # COLMAP coordinates -> pixel-centre coordinates
        np.testing.assert_allclose(centroid_near(image, expected, 5), expected, atol=0.05)


def test_render_view_refuses_quads_behind_the_camera():
    R, t = look_at([0, 0, 0], [0, 0, 1])
    camera = pinhole("a.png", np.diag([100.0, 100, 1]), R, t, 64, 48)
    behind = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, 2], [-1, 1, 2]], float)
    with pytest.raises(ValueError, match="behind the camera"):
        render_view([TexturedQuad(np.zeros((4, 4, 3), np.uint8), behind)], camera)


def align_to_truth(estimated: dict, truth: dict) -> tuple[np.ndarray, float, np.ndarray]:
    """Similarity (R, s, t) with centre_est ~ s R centre_true + t (rotations from all cameras)."""
    names = sorted(truth)
    M = sum(truth[n].R.T @ estimated[n].R for n in names)  # = sum R_world^T, up to noise
    U, _, Vt = np.linalg.svd(M)
    R_world = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    a = np.array([R_world @ truth[n].center for n in names])
    b = np.array([estimated[n].center for n in names])
    a0, b0 = a - a.mean(0), b - b.mean(0)
    s = (a0 * b0).sum() / (a0**2).sum()
    return R_world, s, b.mean(0) - s * a.mean(0)


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.mark.parametrize(
    ("known_intrinsics", "max_rotation_deg", "max_centre_error"),
    # Unknown intrinsics (one shared camera, as from one video) couple with the baseline
    # on 5 near-planar views: a few percent of focal error shows as centre error.
    [(True, 0.3, 0.01), (False, 0.5, 0.02)],
)
def test_reconstruction_registers_every_image_at_its_true_pose(
    posed_scene, scene_matches, tmp_path, known_intrinsics, max_rotation_deg, max_centre_error
):
    features, matches = scene_matches
    truth = read_colmap_model(posed_scene / "sparse")
    intrinsics = None
    if known_intrinsics:
        intrinsics = tmp_path / "intrinsics.txt"
        intrinsics.write_text(
            "".join(
                f"{c.name} PINHOLE 320 240 {' '.join(map(str, c.params))}\n" for c in truth.values()
            )
        )
    database = tmp_path / "db.db"
    import_colmap(
        features, matches, database, intrinsics=intrinsics, single_camera=not known_intrinsics
    )
    report = reconstruct(database, posed_scene / "images", tmp_path / "model", num_threads=2)
    assert report.num_registered == report.num_images == len(truth)
    assert report.unregistered == [] and report.num_points3D > 500
    assert report.mean_reprojection_error < 0.5
    assert sorted(p.name for p in (tmp_path / "model").iterdir()) == [
        "cameras.bin",
        "frames.bin",
        "images.bin",
        "points3D.bin",
        "rigs.bin",
    ]
    estimated = read_colmap_model(tmp_path / "model")
    assert sorted(estimated) == sorted(truth)
    R_world, s, t = align_to_truth(estimated, truth)
    extent = np.ptp(np.array([c.center for c in truth.values()]), axis=0).max()
    for name, true in truth.items():
        est = estimated[name]
        assert rotation_deg(est.R @ R_world @ true.R.T) < max_rotation_deg, name
        centre_error = np.linalg.norm(s * R_world @ true.center + t - est.center) / s
        assert centre_error < max_centre_error * extent, name
    for camera in pycolmap.Reconstruction(str(tmp_path / "model")).cameras.values():
        # Without intrinsics the mapper starts from COLMAP's 1.2 x 320 = 384 px.
        assert camera.params[0] == pytest.approx(260.0, rel=0.05)


def test_reconstruct_refuses_unusable_input_and_keeps_existing_output(
    posed_scene, scene_matches, tmp_path
):
    with pytest.raises(ColmapError, match="no such database"):
        reconstruct(tmp_path / "missing.db", posed_scene / "images", tmp_path / "model")
    empty = tmp_path / "empty.db"
    pycolmap.Database.open(str(empty)).close()
    with pytest.raises(ReconstructionError, match="no verified image pairs"):
        reconstruct(empty, posed_scene / "images", tmp_path / "model")
    output = tmp_path / "model"
    output.mkdir()
    (output / "keep.txt").write_text("mine")
    features, matches = scene_matches
    database = tmp_path / "db.db"
    import_colmap(features, matches, database)
    with pytest.raises(ReconstructionError, match="not empty; pass --overwrite"):
        reconstruct(database, posed_scene / "images", output)
    assert (output / "keep.txt").read_text() == "mine"
    assert not list(tmp_path.glob("model.tmp-*"))
