"""Synthetic image pairs: homography warps with the uncovered area filled from a background.

Homographies map pixel-centre coordinates of image 0 to those of image 1
(``x1 ~ H_0to1 @ [x0, y0, 1]``), as OpenCV's ``warpPerspective`` uses them.
"""

from __future__ import annotations

import cv2
import numpy as np


def warp_homography(
    image: np.ndarray,
    H_0to1: np.ndarray,
    out_size: tuple[int, int],
    background: np.ndarray | None = None,
) -> np.ndarray:
    """Warp ``image`` by ``H_0to1`` into an ``out_size`` (W, H) image.

    Pixels that no source pixel reaches are taken from ``background`` (resized to
    ``out_size``), or left black when there is none: the authors' background fill,
    which keeps a model from learning the warp border.
    """
    w, h = out_size
    warped = cv2.warpPerspective(image, H_0to1, (w, h), flags=cv2.INTER_LINEAR)
    if background is None:
        return warped
    ones = np.ones(image.shape[:2], np.uint8)
    covered = cv2.warpPerspective(ones, H_0to1, (w, h), flags=cv2.INTER_NEAREST) > 0
    fill = cv2.resize(background, (w, h), interpolation=cv2.INTER_AREA)
    return np.where(covered[..., None], warped, fill)


def project_points(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    proj = np.hstack([pts, np.ones((len(pts), 1))]) @ np.asarray(H, np.float64).T
    return proj[:, :2] / proj[:, 2:3]
