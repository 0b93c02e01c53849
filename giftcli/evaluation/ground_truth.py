"""Ground-truth camera poses: Strecha MVS ``.camera`` files and COLMAP models.

Conventions (COLMAP's, used by every pose in gift): ``R``, ``t`` are *cam_from_world*
(``x_cam = R @ X + t``), camera axes x right, y down, z forward, and the principal
point in ``K`` puts the top-left image *corner* at (0, 0), i.e. the centre of the
top-left pixel at (0.5, 0.5).

Dataset layouts read by :func:`load_ground_truth`::

    SEQUENCE/images/<name>            the images
    SEQUENCE/images/<name>.camera     Strecha: one file per image, beside the image,
    SEQUENCE/gt_dense_cameras/<name>.camera   or in a folder of their own (the layout of
                                      the public Strecha MVS release), or
    SEQUENCE/sparse/{cameras,images}.{txt,bin}  (or sparse/0/...): a COLMAP model

Other files (the release's ``K.txt``) are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_write_text
from ..runtime.errors import GiftError


class GroundTruthError(GiftError, ValueError):
    """A dataset whose ground truth is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class PosedImage:
    """One image's camera: intrinsics (a COLMAP camera model) and cam_from_world pose."""

    name: str
    width: int
    height: int
    model: str  # COLMAP camera model name, e.g. "PINHOLE"
    params: tuple[float, ...]  # that model's parameters
    R: np.ndarray  # (3, 3) cam_from_world rotation
    t: np.ndarray  # (3,) cam_from_world translation

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    def to_pycolmap(self):
        """This camera as a ``pycolmap.Camera`` (focal length marked as known)."""
        import pycolmap

        camera = pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )
        camera.has_prior_focal_length = True
        return camera

    def calibration_matrix(self) -> np.ndarray:
        """The 3x3 ``K`` of the pinhole part of the camera model."""
        return np.asarray(self.to_pycolmap().calibration_matrix(), np.float64)


def pinhole(
    name: str, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
) -> PosedImage:
    """A PINHOLE :class:`PosedImage` from ``K`` (skew ignored) and cam_from_world ``R, t``."""
    K = np.asarray(K, np.float64)
    return PosedImage(
        name,
        int(width),
        int(height),
        "PINHOLE",
        (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])),
        np.asarray(R, np.float64).reshape(3, 3),
        np.asarray(t, np.float64).reshape(3),
    )


def cam1_from_cam0(image0: PosedImage, image1: PosedImage) -> tuple[np.ndarray, np.ndarray]:
    """The true relative pose ``(R_0to1, t_0to1)``: camera 0 coordinates to camera 1's."""
    R_0to1 = image1.R @ image0.R.T
    return R_0to1, image1.t - R_0to1 @ image0.t


def read_strecha_camera(path: Path) -> PosedImage:
    """One Strecha ``<image>.camera`` file (K, distortion, R camera-to-world, C, W H).

    The image name is the file name without ``.camera``. R in these files is
    camera-to-world and the vector is the camera centre, so cam_from_world is
    ``(R^T, -R^T C)``.

    Raises:
        GroundTruthError: not 26 numbers, or a rotation that is not one.
    """
    path = Path(path)
    try:
        values = np.array(path.read_text().split(), np.float64)
    except ValueError as e:
        raise GroundTruthError(f"{path}: not a Strecha .camera file ({e})") from e
    if values.size != 26:
        raise GroundTruthError(
            f"{path}: a Strecha .camera file holds 26 numbers, this one {values.size}"
        )
    K = values[:9].reshape(3, 3)
    R_c2w = values[12:21].reshape(3, 3)
    C = values[21:24]
    if not np.isfinite(values).all():
        raise GroundTruthError(f"{path}: holds a value that is not finite")
    if not np.allclose(R_c2w @ R_c2w.T, np.eye(3), atol=1e-4) or np.linalg.det(R_c2w) < 0:
        raise GroundTruthError(f"{path}: the rotation block is not a rotation matrix")
    if min(values[24], values[25]) < 1:
        size = f"{values[24]:g} x {values[25]:g}"
        raise GroundTruthError(f"{path}: image size {size} is not positive")
    if min(K[0, 0], K[1, 1]) <= 0:
        raise GroundTruthError(f"{path}: focal lengths {K[0, 0]:g}, {K[1, 1]:g} are not positive")
    return pinhole(
        path.name[: -len(".camera")],
        K,
        R_c2w.T,
        -R_c2w.T @ C,
        int(round(values[24])),
        int(round(values[25])),
    )


def write_strecha_camera(path: Path, image: PosedImage) -> None:
    """Write ``image`` as a Strecha ``.camera`` file (no distortion), atomically."""
    K = image.calibration_matrix()
    rows = [K[0], K[1], K[2], np.zeros(3), image.R.T[0], image.R.T[1], image.R.T[2]]
    lines = [" ".join(f"{v:.12g}" for v in row) for row in rows]
    lines.append(" ".join(f"{v:.12g}" for v in image.center))
    lines.append(f"{image.width} {image.height}")
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_strecha(camera_dir: Path) -> dict[str, PosedImage]:
    """All ``*.camera`` files in ``camera_dir``, by image name."""
    cameras = [read_strecha_camera(p) for p in sorted(Path(camera_dir).glob("*.camera"))]
    return {c.name: c for c in cameras}


STRECHA_CAMERA_DIRS = ("images", "gt_dense_cameras")
"""The folders of a sequence where Strecha ``.camera`` files are looked for."""


def read_colmap_model(model_dir: Path) -> dict[str, PosedImage]:
    """The posed images of a COLMAP model (text or binary), by image name.

    Raises:
        GroundTruthError: the folder holds no readable model, or an image whose pose or
            camera is not finite, or whose size is not positive.
    """
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 - pycolmap raises bare RuntimeError/ValueError
        raise GroundTruthError(f"{model_dir}: not a readable COLMAP model ({e})") from e
    out = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        posed = PosedImage(
            image.name,
            int(camera.width),
            int(camera.height),
            camera.model_name,
            tuple(float(p) for p in camera.params),
            np.asarray(pose.rotation.matrix(), np.float64),
            np.asarray(pose.translation, np.float64),
        )
        numbers = np.concatenate([posed.params, posed.R.ravel(), posed.t])
        if not np.isfinite(numbers).all() or min(posed.width, posed.height) < 1:
            raise GroundTruthError(
                f"{model_dir}: image {image.name}: a pose or camera that is not finite, or "
                "a size that is not positive"
            )
        out[image.name] = posed
    return out


def write_colmap_model(model_dir: Path, images: list[PosedImage], text: bool = True) -> None:
    """Write posed images as a COLMAP model (one camera per image, no 3D points)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, image in enumerate(images, start=1):
        camera = image.to_pycolmap()
        camera.camera_id = i
        rec.add_camera_with_trivial_rig(camera)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(image_id=i, camera_id=i, name=image.name),
            pycolmap.Rigid3d(np.hstack([image.R, image.t[:, None]])),
        )
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(model_dir))


def _colmap_model_dir(sequence: Path) -> Path | None:
    for candidate in (sequence / "sparse", sequence / "sparse" / "0"):
        if any((candidate / f"images.{ext}").is_file() for ext in ("txt", "bin")):
            return candidate
    return None


def load_ground_truth(sequence: Path) -> tuple[Path, dict[str, PosedImage]]:
    """The image folder and ground-truth cameras of one sequence (layouts: module doc).

    Returns:
        ``(image_dir, {image name: PosedImage})``.

    Raises:
        GroundTruthError: neither layout is found, or it holds no posed image.
    """
    sequence = Path(sequence)
    image_dir = sequence / "images"
    if not image_dir.is_dir():
        raise GroundTruthError(f"{sequence}: no images/ folder")
    found = [sequence / d for d in STRECHA_CAMERA_DIRS if any((sequence / d).glob("*.camera"))]
    model_dir = _colmap_model_dir(sequence)
    if model_dir is not None:
        found.append(model_dir)
    if len(found) > 1:
        raise GroundTruthError(
            f"{sequence}: ground truth in {' and in '.join(map(str, found))}; keep one"
        )
    if not found:
        raise GroundTruthError(
            f"{sequence}: no ground truth (looked for images/*.camera, gt_dense_cameras/*.camera "
            "and sparse/[0/]{cameras,images}.{txt,bin})"
        )
    cameras = read_colmap_model(model_dir) if model_dir is not None else read_strecha(found[0])
    if not cameras:
        raise GroundTruthError(f"{sequence}: the ground truth has no posed image")
    return image_dir, cameras


def find_sequences(dataset: Path) -> list[Path]:
    """``dataset`` itself when it is a sequence (has images/), else its sequence subfolders."""
    dataset = Path(dataset)
    if (dataset / "images").is_dir():
        return [dataset]
    sequences = sorted(p for p in dataset.iterdir() if (p / "images").is_dir())
    if not sequences:
        raise GroundTruthError(
            f"{dataset}: not a sequence (no images/ folder) and has no sequence subfolders"
        )
    return sequences
