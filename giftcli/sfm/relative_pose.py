"""Two-view geometry from matched keypoints: calibrated relative pose (essential matrix,
pycolmap, OpenCV or poselib) and, for pictures without intrinsics, fundamental-matrix inliers.

Keypoints come in gift's convention (centre of the top-left pixel at (0, 0)); they
are shifted to COLMAP's (+0.5) here, the boundary where the cameras' principal points
are defined. Thresholds are in pixels for every estimator.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

logger = logging.getLogger("giftcli")

MIN_MATCHES = 5
"""Fewer matches than this (the 5-point minimum) is a failed estimate, not an attempt."""

ESTIMATORS = ("pycolmap", "opencv", "poselib")

DEFAULT_ESTIMATOR = "poselib"
"""The estimator of ``gift pose-eval``: the most accurate of the three on the posed scenes
of ``make bench`` (docs/evaluation.md, "Posed scenes")."""

DEFAULT_THRESHOLD_PX = 1.0
"""Pose RANSAC threshold: on clean synthetic matches, pycolmap's estimate degrades
visibly from 2 px up (0.05 deg at 0.5 px, 0.8 deg at 2 px, 2 deg at 4 px)."""


@dataclass
class PoseEstimate:
    """A relative pose ``x1 = R_0to1 x0 + t_0to1`` (unit ``t``), or a failure."""

    success: bool
    R_0to1: np.ndarray | None
    t_0to1: np.ndarray | None
    inlier_mask: np.ndarray  # (M,) bool over the matches

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_mask.sum())

    @classmethod
    def failure(cls, num_matches: int) -> PoseEstimate:
        return cls(False, None, None, np.zeros(num_matches, bool))


def estimate_relative_pose(
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    camera0,
    camera1,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    method: str = DEFAULT_ESTIMATOR,
    random_seed: int = 0,
) -> PoseEstimate:
    """Calibrated relative pose of camera 1 w.r.t. camera 0 from matched keypoints.

    ``pycolmap``: LO-RANSAC on the essential matrix scoring the tangent Sampson error
    in px, then non-linear refinement on its inliers. ``opencv``: ``findEssentialMat``
    (RANSAC) on undistorted normalised points with the threshold divided by the mean
    focal length, each of its stacked solutions tried with ``recoverPose``, the one
    with most cheirality inliers kept. ``poselib``: ``poselib.estimate_relative_pose``,
    LO-RANSAC on the essential matrix scoring the Sampson error in px, then bundle
    refinement of the pose with a Cauchy loss on its inliers (the estimator of the
    LightGlue / glue-factory two-view benchmarks).

    Shape:
        keypoints0, keypoints1: (M, 2), row i of one matches row i of the other.

    Args:
        camera0, camera1: ``pycolmap.Camera`` intrinsics of the two images.

    Returns:
        A :class:`PoseEstimate`; ``success`` is False with fewer than
        :data:`MIN_MATCHES` matches or when the estimator finds nothing (or, OpenCV's,
        gives up on a degenerate sample).
    """
    import pycolmap

    if method not in ESTIMATORS:
        raise ValueError(f"unknown estimator {method!r}; choose from {list(ESTIMATORS)}")
    p0 = np.asarray(keypoints0, np.float64).reshape(-1, 2) + 0.5
    p1 = np.asarray(keypoints1, np.float64).reshape(-1, 2) + 0.5
    if len(p0) != len(p1):
        raise ValueError(f"{len(p0)} keypoints in image 0 but {len(p1)} in image 1")
    if len(p0) < MIN_MATCHES:
        return PoseEstimate.failure(len(p0))
    if method == "opencv":
        return _opencv_pose(p0, p1, camera0, camera1, threshold_px, random_seed)
    if method == "poselib":
        return _poselib_pose(p0, p1, camera0, camera1, threshold_px, random_seed)
    options = pycolmap.RANSACOptions(max_error=threshold_px, random_seed=random_seed)
    result = pycolmap.estimate_relative_pose(camera0, p0, camera1, p1, options)
    if result is None:
        return PoseEstimate.failure(len(p0))
    mask = np.asarray(result["inlier_mask"], bool).reshape(-1)
    pose = result["cam2_from_cam1"]
    refined = pycolmap.refine_relative_pose(pose, camera0, p0, camera1, p1, mask)
    if refined is not None:
        pose = refined["cam2_from_cam1"]
    t = np.asarray(pose.translation, np.float64)
    return PoseEstimate(
        True, np.asarray(pose.rotation.matrix(), np.float64), t / np.linalg.norm(t), mask
    )


def _opencv_pose(p0, p1, camera0, camera1, threshold_px, random_seed) -> PoseEstimate:
    n0 = np.asarray(camera0.cam_from_img(p0), np.float64)
    n1 = np.asarray(camera1.cam_from_img(p1), np.float64)
    focal = (camera0.mean_focal_length() + camera1.mean_focal_length()) / 2
    cv2.setRNGSeed(random_seed)
    try:
        E, mask = cv2.findEssentialMat(
            n0, n1, np.eye(3), method=cv2.RANSAC, prob=0.99999, threshold=threshold_px / focal
        )
    except cv2.error as e:  # its five-point solver asserts on some degenerate samples
        logger.debug("findEssentialMat failed on %d matches: %s", len(p0), e)
        return PoseEstimate.failure(len(p0))
    if E is None or mask is None:
        return PoseEstimate.failure(len(p0))
    best = PoseEstimate.failure(len(p0))
    for candidate in np.split(E, len(E) // 3):
        count, R, t, pose_mask = cv2.recoverPose(candidate, n0, n1, np.eye(3), mask=mask.copy())
        if count > best.num_inliers:
            t = t.reshape(3)
            best = PoseEstimate(True, R, t / np.linalg.norm(t), pose_mask.reshape(-1) > 0)
    return best


def _poselib_pose(p0, p1, camera0, camera1, threshold_px, random_seed) -> PoseEstimate:
    import poselib

    cameras = [
        poselib.Camera(c.model.name, [float(v) for v in c.params], c.width, c.height)
        for c in (camera0, camera1)
    ]
    ransac = {"max_epipolar_error": threshold_px, "seed": random_seed}
    pose, info = poselib.estimate_relative_pose(p0, p1, *cameras, ransac, {})
    mask = np.asarray(info.get("inliers", []), bool).reshape(-1)
    t = np.asarray(pose.t, np.float64)
    if mask.shape != (len(p0),) or mask.sum() < MIN_MATCHES or not np.linalg.norm(t) > 0:
        return PoseEstimate.failure(len(p0))
    return PoseEstimate(True, np.asarray(pose.R, np.float64), t / np.linalg.norm(t), mask)


def fundamental_inliers(
    keypoints0: np.ndarray, keypoints1: np.ndarray, threshold_px: float = 2.0
) -> np.ndarray:
    """(M,) bool inliers of a RANSAC fundamental matrix (OpenCV; no intrinsics needed).

    Fewer than 8 matches, or no model found, gives all False.
    """
    p0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    p1 = np.asarray(keypoints1, np.float64).reshape(-1, 2)
    if len(p0) < 8:
        return np.zeros(len(p0), bool)
    cv2.setRNGSeed(0)
    F, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, threshold_px, 0.9999)
    if F is None or mask is None:
        return np.zeros(len(p0), bool)
    return mask.reshape(-1) > 0
