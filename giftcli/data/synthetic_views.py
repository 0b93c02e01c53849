"""Synthetic image pairs: homography warps with the uncovered area filled from a background.

Homographies map pixel-centre coordinates of image 0 to those of image 1
(``x1 ~ H_0to1 @ [x0, y0, 1]``), as OpenCV's ``warpPerspective`` uses them. An image
of size (W, H) covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` and its centre is
``((W - 1) / 2, (H - 1) / 2)``.

The seeded second views of the evaluation splits (see docs/evaluation.md):

- ``illum``: the same geometry (identity H), a random illumination change;
- ``view``: a SuperPoint-style random homography (:func:`sample_homography`);
- ``es``: scale ``2 ** +-U(1.5, 2)`` about the centre plus a random shift (ES-HPatches);
- ``er``: in-plane rotation about the centre, ``U(-90, 90)`` degrees as in the authors'
  code (``er_range="code"``) or ``U(-180, 180)`` as the paper states (``"paper"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SPLITS = ("illum", "view", "es", "er")
"""The synthetic splits, in the paper's table order (Illum, View, ES, ER)."""
ER_MAX_DEG = {"code": 90.0, "paper": 180.0}
"""Largest ER rotation: the authors' code (+-90 deg) or the paper's text (+-180 deg)."""
ES_LOG2_RANGE = (1.5, 2.0)
"""ES scale factors are ``2 ** -U(1.5, 2)`` (x0.25-0.354), inverted half the time (x2.83-4)."""
SYNTHETIC_SIZE = (480, 360)
"""(W, H) of synthetic images, the paper's evaluation size."""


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


def _about_centre(linear: np.ndarray, size: tuple[int, int], shift=(0.0, 0.0)) -> np.ndarray:
    """The homography ``x -> linear @ (x - c) + c + shift`` with c the image centre."""
    c = (np.asarray(size, np.float64) - 1.0) / 2.0
    H = np.eye(3)
    H[:2, :2] = linear
    H[:2, 2] = c - linear @ c + np.asarray(shift, np.float64)
    return H


def rotation_homography(angle_deg: float, size: tuple[int, int]) -> np.ndarray:
    """Rotation by ``angle_deg`` about the centre of a (W, H) image.

    Same sense as the group warps (``giftcli.model.group_sampling``): a positive angle turns
    the content clockwise on screen.
    """
    t = np.deg2rad(angle_deg)
    return _about_centre(np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]), size)


def scale_homography(
    scale: float, size: tuple[int, int], shift: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """Scaling by ``scale`` about the centre of a (W, H) image, then a ``shift`` in px.

    ``scale > 1`` zooms in (image 1 shows the central ``1/scale`` of image 0).
    """
    return _about_centre(np.eye(2) * scale, size, shift)


def sample_extreme_scale(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """ES-HPatches' scaling: ``2 ** -U(1.5, 2)``, inverted with probability 1/2.

    The shift is uniform within the range where a zoomed-in image still covers the
    frame and a zoomed-out one stays inside it (``|shift| <= |s - 1| * size / 2``).
    """
    scale = 2.0 ** -rng.uniform(*ES_LOG2_RANGE)
    if rng.random() < 0.5:
        scale = 1.0 / scale
    limit = abs(scale - 1.0) * np.asarray(size, np.float64) / 2.0
    return scale_homography(scale, size, tuple(rng.uniform(-limit, limit)))


@dataclass(frozen=True)
class HomographyConfig:
    """Settings of :func:`sample_homography`, named as in SuperPoint's ``sample_homography``.

    Defaults are SuperPoint's COCO warped-pair settings (scaling and perspective
    amplitude 0.2, patch ratio 0.85, artifacts allowed) with the rotation limited to
    +-30 deg: HPatches viewpoint pairs rotate little, and extreme rotation is what the
    ``er`` split measures.
    """

    perspective: bool = True
    scaling: bool = True
    rotation: bool = True
    translation: bool = True
    n_scales: int = 5
    n_angles: int = 25
    scaling_amplitude: float = 0.2
    perspective_amplitude_x: float = 0.2
    perspective_amplitude_y: float = 0.2
    patch_ratio: float = 0.85
    max_angle_deg: float = 30.0
    allow_artifacts: bool = True
    translation_overflow: float = 0.0


def truncated_normal(
    rng: np.random.Generator, mean: float, std: float, n: int | tuple[int, ...]
) -> np.ndarray:
    """Normal samples redrawn until within two standard deviations (TensorFlow's rule)."""
    out = rng.normal(mean, std, n)
    bad = np.abs(out - mean) > 2 * std
    while bad.any():
        out[bad] = rng.normal(mean, std, int(bad.sum()))
        bad = np.abs(out - mean) > 2 * std
    return out


def _pick_valid(rng: np.random.Generator, quads: np.ndarray, allow_artifacts: bool) -> np.ndarray:
    """One of the candidate quads (the first is the fallback), inside the unit square if asked."""
    if allow_artifacts:
        valid = np.arange(1, len(quads))
    else:
        valid = np.flatnonzero(np.all((quads >= 0.0) & (quads < 1.0), axis=(1, 2)))
        valid = valid if len(valid) else np.array([0])
    return quads[rng.choice(valid)]


def sample_homography(
    rng: np.random.Generator,
    size: tuple[int, int],
    config: HomographyConfig = HomographyConfig(),
) -> np.ndarray:
    """A random viewpoint change for a (W, H) image, after SuperPoint's ``sample_homography``.

    A centred patch of image 0 (``patch_ratio`` of each side) gets a random perspective
    tilt, then a scale, a translation and a rotation (each about the patch's mean), and
    ``H_0to1`` maps that quad onto the whole of image 1.
    """
    c = config
    quad = (1 - c.patch_ratio) / 2 + np.array([[0, 0], [0, 1], [1, 1], [1, 0]]) * c.patch_ratio
    margin = (1 - c.patch_ratio) / 2
    if c.perspective:
        amp_x, amp_y = c.perspective_amplitude_x, c.perspective_amplitude_y
        if not c.allow_artifacts:
            amp_x, amp_y = min(amp_x, margin), min(amp_y, margin)
        dy = truncated_normal(rng, 0.0, amp_y / 2, 1)[0]
        left, right = truncated_normal(rng, 0.0, amp_x / 2, 2)
        quad = quad + np.array([[left, dy], [left, -dy], [right, dy], [right, -dy]])
    if c.scaling:
        scales = np.concatenate(
            [[1.0], truncated_normal(rng, 1.0, c.scaling_amplitude / 2, c.n_scales)]
        )
        centre = quad.mean(axis=0)
        quad = _pick_valid(
            rng, (quad - centre)[None] * scales[:, None, None] + centre, c.allow_artifacts
        )
    if c.translation:
        t_min, t_max = quad.min(axis=0), (1 - quad).min(axis=0)
        if c.allow_artifacts:
            t_min, t_max = t_min + c.translation_overflow, t_max + c.translation_overflow
        # low + (high - low) * u, as TensorFlow does even when the bounds cross
        quad = quad - t_min + (t_max + t_min) * rng.random(2)
    if c.rotation:
        angles = np.deg2rad(
            np.concatenate([[0.0], np.linspace(-c.max_angle_deg, c.max_angle_deg, c.n_angles)])
        )
        cos, sin = np.cos(angles), np.sin(angles)
        rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (A, 2, 2)
        centre = quad.mean(axis=0)
        quad = _pick_valid(rng, (quad - centre)[None] @ rot + centre, c.allow_artifacts)
    unit = np.array([[0, 0], [0, 1], [1, 1], [1, 0]], np.float64)
    wh = np.asarray(size, np.float64)
    # unit-square corners are pixel-area corners: u -> u * W - 0.5
    src, dst = quad * wh - 0.5, unit * wh - 0.5
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(
        np.float64
    )


def change_illumination(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random global lighting change: gamma, colour gains and smooth shading.

    Gamma is log-uniform in [1/2, 2], each channel's gain U(0.6, 1.4), and a smooth
    multiplicative shading field (low-frequency noise) varies by up to +-40%.
    """
    h, w = image.shape[:2]
    x = (image.astype(np.float32) / 255.0) ** np.float32(2.0 ** rng.uniform(-1.0, 1.0))
    x = x * rng.uniform(0.6, 1.4, 3).astype(np.float32)
    coarse = rng.uniform(-1.0, 1.0, (4, 4)).astype(np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    x = x * (1.0 + np.float32(rng.uniform(0.1, 0.4)) * np.clip(field, -1, 1))[..., None]
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def crop_to_size(
    image: np.ndarray,
    size: tuple[int, int] = SYNTHETIC_SIZE,
    rng: np.random.Generator | None = None,
    min_fraction: float = 0.7,
) -> np.ndarray:
    """Crop a region of aspect W:H and resize it to ``size`` (W, H).

    With ``rng`` the region spans U(``min_fraction``, 1) of the largest such region at
    a random place; without it, the largest region, centred (deterministic).
    """
    h, w = image.shape[:2]
    out_w, out_h = size
    full = min(w / out_w, h / out_h)
    frac = rng.uniform(min_fraction, 1.0) if rng is not None else 1.0
    cw, ch = max(1, round(out_w * full * frac)), max(1, round(out_h * full * frac))
    if rng is not None:
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    else:
        x0, y0 = (w - cw) // 2, (h - ch) // 2
    crop = image[y0 : y0 + ch, x0 : x0 + cw]
    interp = cv2.INTER_AREA if cw >= out_w else cv2.INTER_LINEAR
    return cv2.resize(crop, size, interpolation=interp)


def sample_split_homography(
    split: str, size: tuple[int, int], rng: np.random.Generator, er_range: str = "code"
) -> np.ndarray:
    """The random ``H`` of one split's second view, for a (W, H) image."""
    if split == "illum":
        return np.eye(3)
    if split == "view":
        return sample_homography(rng, size)
    if split == "es":
        return sample_extreme_scale(rng, size)
    if split == "er":
        if er_range not in ER_MAX_DEG:
            raise ValueError(f"unknown ER range {er_range!r}; choose from {sorted(ER_MAX_DEG)}")
        limit = ER_MAX_DEG[er_range]
        return rotation_homography(rng.uniform(-limit, limit), size)
    raise ValueError(f"unknown split {split!r}; choose from {list(SPLITS)}")


def synthesize_view(
    split: str,
    image: np.ndarray,
    rng: np.random.Generator,
    background: np.ndarray | None = None,
    er_range: str = "code",
) -> tuple[np.ndarray, np.ndarray]:
    """A seeded second view of ``image`` for ``split`` (same size as ``image``).

    Returns:
        ``(view, H)`` with ``H`` mapping ``image`` pixels to ``view`` pixels. To make
        the ES/ER variant of a pair (image 0, image 1, H_0to1), pass image 1 and use
        ``H @ H_0to1``, as the authors built ES/ER-HPatches.
    """
    size = (image.shape[1], image.shape[0])
    H = sample_split_homography(split, size, rng, er_range)
    if split == "illum":
        return change_illumination(image, rng), H
    return warp_homography(image, H, size, background), H
