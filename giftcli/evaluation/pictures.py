"""Pictures: matches of an image pair (inliers green, outliers red) and keypoints.

Images are (H, W, 3) uint8 RGB and keypoints (N, 2) in pixel-centre coordinates, as
everywhere in gift; pictures are written with :func:`giftcli.io.images.write_png`.
"""

from __future__ import annotations

import cv2
import numpy as np

INLIER_RGB = (0, 200, 0)
OUTLIER_RGB = (230, 0, 0)
KEYPOINT_RGB = (255, 210, 0)
LABEL_HEIGHT = 32
_SHIFT = 4  # OpenCV sub-pixel drawing: coordinates in 1/16 px


def _fixed(point: np.ndarray) -> tuple[int, int]:
    return int(round(point[0] * (1 << _SHIFT))), int(round(point[1] * (1 << _SHIFT)))


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    inlier_mask: np.ndarray | None = None,
    max_matches: int | None = None,
    gap: int = 10,
    label: str | None = None,
) -> np.ndarray:
    """The two images side by side with a line per match.

    Shape:
        keypoints0, keypoints1: (M, 2) matched keypoints, row i with row i.
        inlier_mask: (M,) bool; None draws every match as an inlier.

    Args:
        max_matches: draw at most this many, evenly spread over the matches (readability).
        label: a line of text in a white band above the images (e.g. the descriptor and
            the counts).

    Returns:
        (max(H0, H1), W0 + gap + W1, 3) uint8 RGB, :data:`LABEL_HEIGHT` rows more with a
        label. Outliers are drawn first, so inliers stay visible on top.
    """
    (h0, w0), (h1, w1) = image0.shape[:2], image1.shape[:2]
    canvas = np.full((max(h0, h1), w0 + gap + w1, 3), 255, np.uint8)
    canvas[:h0, :w0] = image0
    canvas[:h1, w0 + gap :] = image1
    k0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    k1 = np.asarray(keypoints1, np.float64).reshape(-1, 2) + [w0 + gap, 0]
    if len(k0) != len(k1):
        raise ValueError(f"{len(k0)} matched keypoints in image 0 but {len(k1)} in image 1")
    mask = np.ones(len(k0), bool) if inlier_mask is None else np.asarray(inlier_mask, bool)
    if mask.shape != (len(k0),):
        raise ValueError(f"inlier mask of shape {mask.shape} for {len(k0)} matches")
    if max_matches is not None and len(k0) > max_matches:
        keep = np.linspace(0, len(k0) - 1, max_matches).round().astype(int)
        k0, k1, mask = k0[keep], k1[keep], mask[keep]
    for inliers, colour in ((False, OUTLIER_RGB), (True, INLIER_RGB)):
        for p0, p1 in zip(k0[mask == inliers], k1[mask == inliers], strict=True):
            cv2.line(canvas, _fixed(p0), _fixed(p1), colour, 1, cv2.LINE_AA, _SHIFT)
            for p in (p0, p1):
                cv2.circle(canvas, _fixed(p), 2 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
    if label:
        band = np.full((LABEL_HEIGHT, canvas.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        canvas = np.vstack([band, canvas])
    return canvas


def draw_keypoints(
    image: np.ndarray, keypoints: np.ndarray, colour: tuple[int, int, int] = KEYPOINT_RGB
) -> np.ndarray:
    """The image with a small ring at each (N, 2) keypoint -> (H, W, 3) uint8 RGB."""
    canvas = np.ascontiguousarray(image, np.uint8).copy()
    for p in np.asarray(keypoints, np.float64).reshape(-1, 2):
        cv2.circle(canvas, _fixed(p), 3 << _SHIFT, colour, 1, cv2.LINE_AA, _SHIFT)
    return canvas
