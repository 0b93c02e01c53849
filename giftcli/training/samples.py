"""Training samples: a synthetic image pair with known correspondences and negatives.

Follows the reference recipe: crop and resize a training image (image 0), warp it
by a random homography with the uncovered area filled from another image (image 1),
augment both photometrically, sample points with strong Harris responses that land
inside image 1, perturb their targets with truncated-normal label noise, and lay a
regular grid of negative candidates with a random offset over image 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..data.synthetic_views import project_points, truncated_normal, warp_homography
from ..io.images import read_image, resize_max, to_gray
from ..model.group_sampling import GroupGrid
from .homography_modes import AUTHORS_MODES, MotionMode, local_scale_rotation, sample_motion
from .photometric import augment

DOG_SIZES = (1.82, 1.98, 2.14, 2.39, 2.61, 2.95, 3.39, 4.15, 5.18, 8.04, 29.12)
"""DoG keypoint diameters in px at 11 evenly spaced quantiles, 1 % to 99 %: DoG (1024
keypoints) on the 111 training images at 480x360, the test size, measured once
(campaign/EXPERIMENTS.md, "Window ablations")."""


def draw_sizes(table: tuple[float, ...], count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` sizes whose quantiles are ``table`` (evenly spaced), log-linear between.

    A two-entry table ``(lo, hi)`` is the log-uniform distribution on ``[lo, hi]``.
    """
    logs = np.log2(np.asarray(table, np.float64))
    return 2.0 ** np.interp(rng.uniform(0.0, 1.0, count), np.linspace(0, 1, len(logs)), logs)


@dataclass(frozen=True)
class SampleConfig:
    """Geometry of the training samples (defaults: the CPU recipe, see docs/model.md)."""

    width: int = 320
    height: int = 240
    num_points: int = 256
    harris_percentile: float = 90.0
    edge: int = 8
    label_noise_px: float = 3.0
    grid_interval: int = 8
    crop_probability: float = 0.8
    augment_effects: int = 5
    modes: tuple[MotionMode, ...] = AUTHORS_MODES
    window_noise: tuple[float, float] = (0.1, 10.0)
    """Detector error of simulated detections: std in octaves and in degrees."""
    window_sizes: tuple[float, ...] = DOG_SIZES
    """Simulated detector sizes in px at evenly spaced quantiles (see :func:`draw_sizes`)."""


@dataclass
class TrainingSample:
    """One pair. ``points1`` are the (noisy) true matches of ``points0``.

    ``grid1`` holds the negative candidates of image 1 in raster order, shape
    (rows * cols, 2), and ``grid_shape`` = (rows, cols). ``scale_offset`` and
    ``rotation_offset`` are the group-grid shifts between the two images at each
    point (image 1 element (s, r) ~ image 0 element (s + ds, r + dr)).
    """

    image0: np.ndarray
    image1: np.ndarray
    H_0to1: np.ndarray
    points0: np.ndarray
    points1: np.ndarray
    grid1: np.ndarray
    grid_shape: tuple[int, int]
    scale_offset: np.ndarray
    rotation_offset: np.ndarray
    grid_step: float
    local_scale: np.ndarray
    local_angle: np.ndarray


@dataclass
class Detections:
    """Simulated detector geometry (OpenCV sizes in px, angles in deg) of a sample's points.

    ``*0`` belong to ``points0``, ``*1`` to ``points1`` followed by ``grid1``.
    """

    sizes0: np.ndarray
    angles0: np.ndarray
    sizes1: np.ndarray
    angles1: np.ndarray


def simulate_detections(
    sample: TrainingSample, cfg: SampleConfig, rng: np.random.Generator
) -> Detections:
    """Detector sizes and angles for a sample, as DoG would measure them.

    Image-0 points get a random size and orientation; their matches in image 1 get
    the same ones moved by the homography's local scale and rotation, plus the
    detector's error (``cfg.window_noise``); the negative candidates get independent
    random ones. Group windows placed from these see what inference will see.
    """
    n, g = len(sample.points0), len(sample.grid1)
    noise_oct, noise_deg = cfg.window_noise
    sizes0 = draw_sizes(cfg.window_sizes, n, rng)
    angles0 = rng.uniform(0.0, 360.0, n)
    sizes1 = sizes0 * sample.local_scale * 2.0 ** rng.normal(0.0, noise_oct, n)
    angles1 = (angles0 + sample.local_angle + rng.normal(0.0, noise_deg, n)) % 360.0
    grid_sizes = draw_sizes(cfg.window_sizes, g, rng)
    grid_angles = rng.uniform(0.0, 360.0, g)
    return Detections(
        sizes0,
        angles0,
        np.concatenate([sizes1, grid_sizes]),
        np.concatenate([angles1, grid_angles]),
    )


class ImagePool:
    """Training images decoded once and kept at a working resolution in memory."""

    def __init__(self, paths: list, max_side: int) -> None:
        if len(paths) < 2:
            raise ValueError("training needs at least 2 images (one more for backgrounds)")
        self.paths = list(paths)
        self.images = [resize_max(read_image(p), max_side)[0] for p in self.paths]

    def __len__(self) -> int:
        return len(self.images)


def _crop_resize(img: np.ndarray, cfg: SampleConfig, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    if rng.random() < cfg.crop_probability:
        # crop about the target aspect, 0.8-1.2 of the largest such window
        base = min(w / cfg.width, h / cfg.height)
        cw = min(w, int(cfg.width * base * rng.uniform(0.8, 1.2)))
        ch = min(h, int(cfg.height * base * rng.uniform(0.8, 1.2)))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        img = img[y0 : y0 + ch, x0 : x0 + cw]
    return cv2.resize(img, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)


def _harris_points(
    img0: np.ndarray, H: np.ndarray, cfg: SampleConfig, rng: np.random.Generator
) -> np.ndarray:
    response = cv2.cornerHarris(to_gray(img0).astype(np.float32), 2, 3, 0.04)
    ys, xs = np.mgrid[: cfg.height, : cfg.width]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    tgt = project_points(H, pts)
    e = cfg.edge
    inside0 = (pts[:, 0] > e) & (pts[:, 0] < cfg.width - e) & (pts[:, 1] > e)
    inside0 &= pts[:, 1] < cfg.height - e
    inside1 = (tgt[:, 0] > e) & (tgt[:, 0] < cfg.width - e) & (tgt[:, 1] > e)
    inside1 &= tgt[:, 1] < cfg.height - e
    strong = response.ravel() > np.percentile(response, cfg.harris_percentile)
    candidates = np.flatnonzero(inside0 & inside1 & strong)
    if len(candidates) == 0:
        candidates = np.flatnonzero(inside0 & inside1)
    if len(candidates) == 0:
        return np.zeros((0, 2))
    pick = rng.choice(candidates, cfg.num_points, replace=len(candidates) < cfg.num_points)
    return pts[pick]


def make_sample(
    pool: ImagePool, index: int, cfg: SampleConfig, rng: np.random.Generator, grid: GroupGrid
) -> TrainingSample | None:
    """Build the sample of image ``index``; ``None`` when no point lands in image 1.

    The local scale and rotation of H become integer offsets on the group ``grid``
    (``round(log(scale) / log(scale_step))``, ``round(angle / rotation_step)``).
    """
    img0 = _crop_resize(pool.images[index], cfg, rng)
    H, _ = sample_motion(cfg.width, cfg.height, rng, cfg.modes)
    other = (index + 1 + int(rng.integers(0, len(pool) - 1))) % len(pool)
    background = _crop_resize(pool.images[other], cfg, rng)
    img1 = warp_homography(img0, H, (cfg.width, cfg.height), background)
    points0 = _harris_points(img0, H, cfg, rng)
    if len(points0) == 0:
        return None
    points1 = project_points(H, points0)
    points1 = points1 + truncated_normal(rng, 0.0, cfg.label_noise_px / 2, points1.shape)
    scale, angle = local_scale_rotation(H, points0)
    scale_offset = np.rint(np.log(scale) / np.log(grid.scale_step)).astype(np.int64)
    rotation_offset = np.rint(angle / grid.rotation_step).astype(np.int64)
    step = cfg.grid_interval
    ox, oy = rng.uniform(0, step, 2)
    xs = np.arange(ox, cfg.width, step)
    ys = np.arange(oy, cfg.height, step)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    return TrainingSample(
        augment(img0, rng, cfg.augment_effects),
        augment(img1, rng, cfg.augment_effects),
        H,
        points0,
        points1,
        grid,
        (len(ys), len(xs)),
        scale_offset,
        rotation_offset,
        float(step),
        scale,
        angle,
    )
