"""Rolled copies of posed images: the real-photo counterpart of an in-plane rotation.

A view rolled by ``theta`` about its optical axis is the image warped by
``K Rz(theta) K^-1`` (a rotation about the principal point, on the same canvas, the
corners that leave it lost and those that enter it black), seen by the same intrinsics
with the cam_from_world pose ``(Rz R, Rz t)``. :func:`write_rolled_sequence` writes a
sequence's images beside their rolled copies, with ground truth for both, so that one
features file serves the upright pairs ``(i, j)`` and the rolled ones ``(i, rolled j)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..io.images import read_image, write_jpeg
from ..types import Pair
from .ground_truth import PosedImage, load_ground_truth, write_strecha_camera

ROLLED_SUFFIX = "-rolled"


def roll_rotation(theta_deg: float) -> np.ndarray:
    """The camera-frame rotation about the optical (z) axis by ``theta_deg``: image x
    turns towards image y, clockwise on screen."""
    c, s = np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rolled_camera(camera: PosedImage, theta_deg: float, name: str) -> PosedImage:
    """``camera`` rolled by ``theta_deg`` about its optical axis, named ``name``."""
    Rz = roll_rotation(theta_deg)
    return PosedImage(
        name, camera.width, camera.height, camera.model, camera.params, Rz @ camera.R, Rz @ camera.t
    )


def roll_image(image: np.ndarray, camera: PosedImage, theta_deg: float) -> np.ndarray:
    """``image`` (seen by ``camera``, a pinhole model) as the camera rolled by
    ``theta_deg`` sees it: the warp ``K Rz K^-1`` on the same canvas, bicubic."""
    K = camera.calibration_matrix()
    H = K @ roll_rotation(theta_deg) @ np.linalg.inv(K)
    # COLMAP's pixel coordinates put the top-left corner at 0, OpenCV's the centre.
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    H_cv = np.linalg.inv(shift) @ H @ shift
    return cv2.warpPerspective(
        image, H_cv, (camera.width, camera.height), flags=cv2.INTER_CUBIC, borderValue=0
    )


def rolled_name(name: str) -> str:
    """The file name of ``name``'s rolled copy: ``0003.jpg`` -> ``0003-rolled.jpg``."""
    stem, ext = os.path.splitext(name)
    return f"{stem}{ROLLED_SUFFIX}{ext}"


def write_rolled_sequence(
    sequence: Path, output: Path, seed: int = 0, jpeg_quality: int = 95
) -> tuple[list[Pair], list[Pair]]:
    """Write ``output/images`` (the sequence's images, linked, and their rolled copies,
    each by its own angle drawn uniformly over the full circle) and
    ``output/gt_dense_cameras`` (Strecha camera files of both); a rerun keeps what exists.

    Returns:
        ``(upright pairs, rolled pairs)``: every ``(i, j)``, ``i < j`` in name order, and
        the same pairs with the second image rolled.

    Raises:
        GroundTruthError: the sequence's ground truth is unusable.
        ImageError: an image cannot be read.
    """
    image_dir, cameras = load_ground_truth(sequence)
    names = sorted(cameras)
    angles = np.random.default_rng(seed).uniform(0.0, 360.0, len(names))
    images, camera_dir = Path(output) / "images", Path(output) / "gt_dense_cameras"
    images.mkdir(parents=True, exist_ok=True)
    camera_dir.mkdir(exist_ok=True)
    for name, theta in zip(names, angles, strict=True):
        link = images / name
        if not link.exists():
            link.symlink_to((image_dir / name).resolve())
        write_strecha_camera(camera_dir / f"{name}.camera", cameras[name])
        rolled = rolled_name(name)
        write_strecha_camera(
            camera_dir / f"{rolled}.camera", rolled_camera(cameras[name], theta, rolled)
        )
        if not (images / rolled).exists():
            picture = roll_image(read_image(image_dir / name), cameras[name], theta)
            write_jpeg(images / rolled, picture, jpeg_quality)
    upright = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    return upright, [(a, rolled_name(b)) for a, b in upright]
