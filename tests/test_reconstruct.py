"""The synthetic posed scene renders what its cameras see, and incremental mapping on it
registers every image with the true poses up to a similarity transform."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from conftest import centroid_near, has_only_colmap3_tables, pose_errors

from giftcli.evaluation.ground_truth import pinhole, read_colmap_model
from giftcli.evaluation.plane_scenes import TexturedQuad, look_at, render_view
from giftcli.io.colmap.cameras import CameraOptions
from giftcli.io.colmap.schema import ColmapError, read_schema
from giftcli.sfm.colmap_import import import_colmap
from giftcli.sfm.reconstruction import ReconstructionError, reconstruct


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


@pytest.mark.parametrize(
    ("known_intrinsics", "max_rotation_deg", "max_centre_error", "schema"),
    # Unknown intrinsics (one shared camera, as from one video) couple with the baseline
    # on 5 near-planar views: a few percent of focal error shows as centre error.
    # Each database schema once.
    [(True, 0.3, 0.01, 4), (False, 0.5, 0.02, 3)],
)
def test_reconstruction_registers_every_image_at_its_true_pose(
    posed_scene,
    scene_matches,
    tmp_path,
    known_intrinsics,
    max_rotation_deg,
    max_centre_error,
    schema,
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
        features,
        matches,
        database,
        cameras=CameraOptions(intrinsics=intrinsics, single=not known_intrinsics),
        schema=schema,
    )
    report = reconstruct(database, posed_scene / "images", tmp_path / "model", num_threads=2)
    assert read_schema(database).schema == schema  # the mapper's pycolmap upgrade undone
    assert has_only_colmap3_tables(database) == (schema == 3)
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
    for name, (rotation_error, centre_error) in pose_errors(estimated, truth).items():
        assert rotation_error < max_rotation_deg and centre_error < max_centre_error, name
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
