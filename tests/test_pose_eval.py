"""Pose evaluation: ground-truth readers, error metrics, estimators on a rendered posed
scene, and failures that count as 180 degrees."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import sift_features_and_matches

from giftcli.evaluation.ground_truth import (
    GroundTruthError,
    cam1_from_cam0,
    load_ground_truth,
    pinhole,
    read_colmap_model,
    read_strecha_camera,
    write_strecha_camera,
)
from giftcli.evaluation.pose_eval import (
    PoseEvalConfig,
    evaluate_matches,
    evaluate_pair,
    evaluate_poses,
    write_results,
)
from giftcli.evaluation.pose_metrics import (
    FAILED_DEG,
    PairResult,
    format_table,
    pose_auc,
    rotation_error_deg,
    summarize,
    translation_error_deg,
)
from giftcli.matching.mutual_nn import MatchConfig
from giftcli.sfm.relative_pose import estimate_relative_pose

DEMO_SCENE = Path(__file__).resolve().parents[1] / "benchmarks" / "demo_scene"


def rotation(axis, degrees) -> np.ndarray:
    import cv2

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(degrees))[0]


def test_error_metrics():
    R = rotation([1, 2, 3], 30)
    assert rotation_error_deg(R, rotation([0, 1, 0], 7) @ R) == pytest.approx(7)
    assert rotation_error_deg(R, R) == pytest.approx(0, abs=1e-6)
    assert rotation_error_deg(np.eye(3), rotation([0, 0, 1], 180)) == pytest.approx(180)
    assert translation_error_deg([1, 0, 0], [2, 0, 0]) == pytest.approx(0)
    assert translation_error_deg([1, 0, 0], [0, 3, 0]) == pytest.approx(90)
    assert translation_error_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(180)  # no sign folding
    assert math.isnan(translation_error_deg([0, 0, 0], [1, 0, 0]))


def test_pose_auc_matches_the_area_by_hand():
    # Recall 0 -> 1/2 -> 1 at errors 0, 2, 6, joined linearly (SuperGlue's trapezoids):
    # up to 5: 0.5 * 2 / 2 + 0.5 * 3 = 2.0; up to 10: 1.0 + 0.75 * 4 + 1.0 * 4 = 7.5.
    assert pose_auc([2.0, 6.0], (5, 10)) == pytest.approx([2.0 / 5, 7.5 / 10])
    assert pose_auc([0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([FAILED_DEG] * 3) == [0.0, 0.0, 0.0]


def test_pose_auc_runs_on_numpy_1(monkeypatch):
    """pyproject allows NumPy >= 1.24, which has no ``np.trapezoid`` (NumPy 2 only)."""
    monkeypatch.delattr(np, "trapezoid", raising=False)
    monkeypatch.delattr(np, "trapz", raising=False)
    assert pose_auc([2.0, 6.0], (5, 10)) == pytest.approx([2.0 / 5, 7.5 / 10])


def test_strecha_camera_files(tmp_path):
    # The published fountain-P11 0000 camera (K, no distortion, R camera-to-world, C, W H).
    text = """2759.48 0 1520.69
0 2764.16 1006.81
0 0 1
0 0 0
0.450927 -0.0945642 -0.887537
-0.892535 -0.0401974 -0.449183
0.00679989 0.994707 -0.102528
-7.28137 -7.57667 0.204446
3072 2048
"""
    path = tmp_path / "0000.png.camera"
    path.write_text(text)
    cam = read_strecha_camera(path)
    R_c2w = np.array(text.split()[12:21], float).reshape(3, 3)
    C = np.array(text.split()[21:24], float)
    assert cam.name == "0000.png" and (cam.width, cam.height) == (3072, 2048)
    assert cam.params == (2759.48, 2764.16, 1520.69, 1006.81)
    np.testing.assert_allclose(cam.R, R_c2w.T)
    # The published R is orthonormal to 6 digits only, hence the tolerance.
    np.testing.assert_allclose(cam.center, C, atol=1e-4)
    np.testing.assert_allclose(cam.R @ C + cam.t, 0, atol=1e-9)  # the centre maps to 0
    # Image-down is along world z (the published data has a vertical z): row 1 of R.
    assert cam.R[1, 2] < -0.99 or cam.R[1, 2] > 0.99

    write_strecha_camera(tmp_path / "copy.png.camera", cam)
    again = read_strecha_camera(tmp_path / "copy.png.camera")
    np.testing.assert_allclose(again.R, cam.R, atol=1e-9)
    np.testing.assert_allclose(again.t, cam.t, atol=1e-4)  # R^-1 != R^T at 6 digits
    assert again.params == cam.params

    path.write_text(" ".join(text.split()[:25]))
    with pytest.raises(GroundTruthError, match=r"0000.png.camera: .* 26 numbers, this one 25"):
        read_strecha_camera(path)


@pytest.mark.parametrize(
    ("index", "value", "message"),
    [
        (25, "-2048", r"image size 3072 x -2048 is not positive"),
        (21, "inf", r"holds a value that is not finite"),
        (0, "nan", r"holds a value that is not finite"),
        (0, "-2759.48", r"focal lengths -2759.48, 2764.16 are not positive"),
    ],
)
def test_strecha_camera_files_with_bad_values_are_refused(tmp_path, index, value, message):
    published = (
        "2759.48 0 1520.69 0 2764.16 1006.81 0 0 1 0 0 0 0.450927 -0.0945642 -0.887537 "
        "-0.892535 -0.0401974 -0.449183 0.00679989 0.994707 -0.102528 -7.28137 -7.57667 "
        "0.204446 3072 2048"
    )
    values = published.split(" ")
    values[index] = value
    path = tmp_path / "0000.jpg.camera"
    path.write_text(" ".join(values))
    with pytest.raises(GroundTruthError, match=rf"0000.jpg.camera: {message}"):
        read_strecha_camera(path)


def test_both_ground_truth_layouts_give_the_same_poses(posed_scene, tmp_path):
    _, colmap = load_ground_truth(posed_scene)
    strecha = tmp_path / "strecha"
    shutil.copytree(posed_scene / "images", strecha / "images")
    for cam in colmap.values():
        write_strecha_camera(strecha / "images" / f"{cam.name}.camera", cam)
    _, from_files = load_ground_truth(strecha)
    assert sorted(from_files) == sorted(colmap)
    for name in colmap:
        np.testing.assert_allclose(from_files[name].R, colmap[name].R, atol=1e-9)
        np.testing.assert_allclose(from_files[name].t, colmap[name].t, atol=1e-9)
        np.testing.assert_allclose(from_files[name].params, colmap[name].params)

    # The public Strecha release: the .camera files in gt_dense_cameras/ beside images/,
    # and a K.txt that is ignored.
    release = tmp_path / "release"
    shutil.copytree(posed_scene / "images", release / "images")
    (release / "gt_dense_cameras").mkdir()
    for f in (strecha / "images").glob("*.camera"):
        shutil.copy(f, release / "gt_dense_cameras" / f.name)
    (release / "K.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    image_dir, from_release = load_ground_truth(release)
    assert image_dir == release / "images"
    for name in colmap:
        np.testing.assert_allclose(from_release[name].R, colmap[name].R, atol=1e-9)
        np.testing.assert_allclose(from_release[name].t, colmap[name].t, atol=1e-9)

    shutil.copytree(posed_scene / "sparse", strecha / "sparse")
    with pytest.raises(GroundTruthError, match="keep one"):
        load_ground_truth(strecha)
    shutil.rmtree(strecha / "sparse")
    shutil.copytree(release / "gt_dense_cameras", strecha / "gt_dense_cameras")
    with pytest.raises(GroundTruthError, match="keep one"):
        load_ground_truth(strecha)
    shutil.rmtree(strecha / "gt_dense_cameras")
    for f in (strecha / "images").glob("*.camera"):
        f.unlink()
    with pytest.raises(GroundTruthError, match="no ground truth"):
        load_ground_truth(strecha)


def test_relative_pose_is_camera0_to_camera1():
    R0, R1 = rotation([0, 1, 0], 10), rotation([1, 0, 1], 20)
    t0, t1 = np.array([0.1, 0.2, 0.3]), np.array([-1.0, 0.5, 0.2])
    K = np.diag([100.0, 100, 1])
    c0, c1 = pinhole("a", K, R0, t0, 10, 10), pinhole("b", K, R1, t1, 10, 10)
    R_0to1, t_0to1 = cam1_from_cam0(c0, c1)
    X = np.array([0.3, -0.7, 5.0])
    np.testing.assert_allclose(R_0to1 @ (R0 @ X + t0) + t_0to1, R1 @ X + t1)


def synthetic_correspondences(noise_px: float, seed: int = 0, outlier_fraction: float = 0.4):
    """300 matches of random 3D points 4-10 m away seen by two 640x480 cameras 1 m apart
    (rotated by 23 deg), with Gaussian noise and ``outlier_fraction`` of image 1's points
    replaced by random ones: ``(k0, k1, camera0, camera1, true inlier mask)``."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    camera0 = pinhole("a.png", K, np.eye(3), np.zeros(3), 640, 480)
    camera1 = pinhole("b.png", K, rotation([1, 4, 2], 23), np.array([-1.0, 0.1, 0.2]), 640, 480)
    X = np.c_[rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(4, 10, 300)]

    def project(camera):
        x = (X @ camera.R.T + camera.t) @ K.T
        return x[:, :2] / x[:, 2:] - 0.5 + rng.normal(0, noise_px, (len(X), 2))

    k0, k1 = project(camera0), project(camera1)
    outliers = rng.random(len(X)) < outlier_fraction
    k1[outliers] = rng.uniform([0, 0], [640, 480], (outliers.sum(), 2))
    return k0, k1, camera0, camera1, ~outliers


def test_the_threshold_is_in_pixels_of_the_images_as_described():
    """Matches with 2 px of noise in 640 px images: at 1 px most are outliers; described at
    160 px (4 original pixels per pixel), the same 1 px threshold is 4 px and keeps them."""
    k0, k1, camera0, camera1, inliers = synthetic_correspondences(2.0, outlier_fraction=0.0)
    config = PoseEvalConfig(threshold_px=1.0)
    full = evaluate_pair("s", camera0, camera1, k0, k1, config)
    described = evaluate_pair("s", camera0, camera1, k0, k1, config, resize_max=160)
    at_4px = evaluate_pair("s", camera0, camera1, k0, k1, PoseEvalConfig(threshold_px=4.0))
    assert full.num_inliers < 0.6 * len(k0) < 0.9 * len(k0) < described.num_inliers
    assert described.num_inliers == at_4px.num_inliers
    assert evaluate_pair("s", camera0, camera1, k0, k1, config, 640).num_inliers == full.num_inliers


@pytest.mark.parametrize(
    ("noise_px", "max_err_R_deg", "max_err_t_deg"), [(0, 0.05, 0.2), (0.5, 0.5, 1)]
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_poselib_recovers_a_known_pose_through_outliers(
    noise_px, max_err_R_deg, max_err_t_deg, seed
):
    k0, k1, camera0, camera1, inliers = synthetic_correspondences(noise_px, seed)
    R_gt, t_gt = cam1_from_cam0(camera0, camera1)
    c0, c1 = camera0.to_pycolmap(), camera1.to_pycolmap()
    estimate = estimate_relative_pose(k0, k1, c0, c1, 1.0, "poselib")
    assert estimate.success
    assert rotation_error_deg(R_gt, estimate.R_0to1) < max_err_R_deg
    assert translation_error_deg(t_gt, estimate.t_0to1) < max_err_t_deg
    assert np.linalg.norm(estimate.t_0to1) == pytest.approx(1)
    assert np.mean(estimate.inlier_mask == inliers) > 0.95  # the outliers are rejected
    # The other direction is the inverse pose: camera 0 seen from camera 1.
    back = estimate_relative_pose(k1, k0, c1, c0, 1.0, "poselib")
    assert rotation_error_deg(R_gt.T, back.R_0to1) < max_err_R_deg
    assert translation_error_deg(-R_gt.T @ t_gt, back.t_0to1) < max_err_t_deg
    # Fewer than 5 matches is a failure, which pose-eval scores as 180 degrees.
    assert not estimate_relative_pose(k0[:4], k1[:4], c0, c1, 1.0, "poselib").success
    failed = evaluate_pair(
        "s", camera0, camera1, k0[:4], k1[:4], PoseEvalConfig(estimator="poselib")
    )
    assert (failed.success, failed.err_R_deg, failed.err_t_deg) == (False, FAILED_DEG, FAILED_DEG)


def test_opencv_on_matches_without_motion_is_a_failed_pose_not_a_crash():
    """The same points in both images (no motion: OpenCV's five-point solver asserts on
    such samples) give a failed estimate, which pose-eval scores as 180 degrees."""
    k0, _, camera0, camera1, _ = synthetic_correspondences(0.0)
    c0 = camera0.to_pycolmap()
    estimate = estimate_relative_pose(k0, k0.copy(), c0, c0, 1.0, "opencv")
    assert not estimate.success
    failed = evaluate_pair("s", camera0, camera0, k0, k0.copy(), PoseEvalConfig(estimator="opencv"))
    assert (failed.success, failed.err_R_deg) == (False, FAILED_DEG)


def test_poselib_agrees_with_pycolmap_on_the_demo_scene(tmp_path):
    """The bundled demo scene, SIFT at 1024 DoG keypoints, all 28 pairs: the two LO-RANSAC
    estimators agree pair by pair within the pose noise, and both are close to the truth."""
    features, matches = sift_features_and_matches(DEMO_SCENE / "images", tmp_path, 1024)
    _, cameras = load_ground_truth(DEMO_SCENE)
    pairs = [(a, b) for a in sorted(cameras) for b in sorted(cameras) if a < b]
    by_estimator = {
        name: evaluate_matches(
            "demo", cameras, features, matches, pairs, PoseEvalConfig(estimator=name)
        )
        for name in ("pycolmap", "poselib")
    }
    colmap, poselib = by_estimator["pycolmap"], by_estimator["poselib"]
    assert len(poselib) == 28 and all(r.success for r in poselib + colmap)
    assert np.median([r.err_R_deg for r in poselib]) < 0.2
    for a, b in zip(colmap, poselib, strict=True):
        assert abs(a.err_R_deg - b.err_R_deg) < max(0.25, 0.5 * a.err_R_deg), (a, b)
        assert abs(a.num_inliers - b.num_inliers) <= 0.1 * a.num_inliers, (a, b)
    auc = {name: summarize(results)["auc_5deg"] for name, results in by_estimator.items()}
    assert auc["poselib"] == pytest.approx(auc["pycolmap"], abs=0.05)


@pytest.mark.parametrize(
    ("estimator", "max_err_R_deg"), [("pycolmap", 0.5), ("opencv", 1.5), ("poselib", 0.5)]
)
def test_small_errors_with_good_matches(posed_scene, scene_matches, estimator, max_err_R_deg):
    features, matches = scene_matches
    _, cameras = load_ground_truth(posed_scene)
    pairs = [(a, b) for a in sorted(cameras) for b in sorted(cameras) if a < b]
    config = PoseEvalConfig(estimator=estimator, threshold_px=1.0)
    results = evaluate_matches("planes", cameras, features, matches, pairs, config)
    assert len(results) == 10 and all(r.success for r in results)
    assert max(r.err_R_deg for r in results) < max_err_R_deg  # OpenCV has no refinement
    assert np.median([r.err_t_deg for r in results]) < 2.0
    assert min(r.num_inliers for r in results) > 100
    summary = summarize(results)
    assert summary["num_failed"] == 0 and summary["frac_err_R_under_5deg"] == 1.0
    assert summary["auc_20deg"] > 0.85


def test_degenerate_pairs_count_as_180_degrees(posed_scene, scene_matches, tmp_path):
    features, matches = scene_matches
    _, cameras = load_ground_truth(posed_scene)
    degenerate = tmp_path / "matches.h5"
    shutil.copy(matches, degenerate)
    with h5py.File(degenerate, "a") as f:
        m0 = f["view00.png/view01.png/matches0"]
        kept = np.flatnonzero(m0[()] >= 0)[:4]  # 4 matches: below the 5-point minimum
        new = np.full(m0.shape, -1, np.int32)
        new[kept] = m0[()][kept]
        m0[...] = new
        f["view00.png/view02.png/matches0"][...] = -1  # no match at all
    pairs = [
        ("view00.png", "view01.png"),
        ("view00.png", "view02.png"),
        ("view01.png", "view02.png"),
    ]
    results = evaluate_matches("planes", cameras, features, degenerate, pairs, PoseEvalConfig())
    assert [r.num_matches for r in results[:2]] == [4, 0]
    for r in results[:2]:
        assert (r.success, r.err_R_deg, r.err_t_deg, r.num_inliers) == (False, 180, 180, 0)
    assert results[2].success and results[2].err_R_deg < 0.5
    summary = summarize(results)
    assert summary["num_pairs"] == 3 and summary["num_failed"] == 2  # counted, not dropped
    assert summary["frac_err_R_under_5deg"] == pytest.approx(1 / 3)
    assert summary["mean_err_R_deg"] > 120
    assert summary["auc_5deg"] < 1 / 3

    # Garbage correspondences: the estimator fails, or its answer is scored as it is.
    rng = np.random.default_rng(0)
    k0, k1 = rng.uniform(0, 320, (60, 2)), rng.uniform(0, 240, (60, 2))
    view0, view1 = cameras["view00.png"], cameras["view01.png"]
    junk = evaluate_pair("planes", view0, view1, k0, k1, PoseEvalConfig())
    assert junk.err_R_deg > 5 or not junk.success
    failed = estimate_relative_pose(
        k0[:4], k1[:4], cameras["view00.png"].to_pycolmap(), cameras["view01.png"].to_pycolmap()
    )
    assert not failed.success and failed.inlier_mask.shape == (4,)


def test_dataset_run_writes_table_json_and_csv(posed_scene, scene_matches, tmp_path):
    features, matches = scene_matches
    report = evaluate_poses(
        posed_scene,
        tmp_path,
        PoseEvalConfig(pairs="consecutive", matcher=MatchConfig()),
        features=features,
        matches=matches,
    )
    results, summaries = report.results, report.summaries
    assert (report.pairs_csv, report.summary_json) == (
        tmp_path / "pose_pairs.csv",
        tmp_path / "pose_summary.json",
    )
    assert [(r.name0, r.name1) for r in results] == [
        (f"view0{i}.png", f"view0{i + 1}.png") for i in range(4)
    ]
    with open(tmp_path / "pose_pairs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and float(rows[0]["err_R_deg"]) == pytest.approx(results[0].err_R_deg)
    doc = json.loads((tmp_path / "pose_summary.json").read_text())
    assert doc["summaries"]["planes"]["num_pairs"] == 4 and len(doc["pairs"]) == 4
    table = format_table(summaries)
    assert "planes" in table and "pose AUC@10 deg" in table and "100.0%" in table

    bad = tmp_path / "pairs.txt"
    bad.write_text("view00.png nothere.png\n")
    with pytest.raises(GroundTruthError, match="without ground truth .*nothere.png"):
        evaluate_poses(
            posed_scene,
            tmp_path / "x",
            PoseEvalConfig(pairs=bad),
            features=features,
            matches=matches,
        )


def test_results_keep_failures_and_nan_as_null(tmp_path):
    results = [
        PairResult("s", "a", "b", 3, 0, FAILED_DEG, FAILED_DEG, False),
        PairResult("s", "a", "c", 90, 80, 1.0, math.nan, True),
    ]
    summaries = {"s": summarize(results)}
    assert results[1].pose_error_deg == 1.0
    write_results(tmp_path, results, summaries, {"note": "test"})
    doc = json.loads((tmp_path / "pose_summary.json").read_text())
    assert doc["pairs"][1]["err_t_deg"] is None and doc["pairs"][0]["err_R_deg"] == 180
    assert doc["summaries"]["s"]["num_failed"] == 1
    assert "-" in format_table({"empty": summarize([])})


def test_colmap_model_reader_matches_the_rendered_cameras(posed_scene):
    cameras = read_colmap_model(posed_scene / "sparse")
    assert len(cameras) == 5
    for cam in cameras.values():
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-9)
        assert cam.model == "PINHOLE" and cam.params == (260.0, 260.0, 160.0, 120.0)
