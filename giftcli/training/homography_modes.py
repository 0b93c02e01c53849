"""The authors' random homographies: six motion modes mixed with fixed probabilities.

A sample perturbs the image's corner quad (perspective, scale and rotation about the
quad's mean, translation) and returns ``H_0to1 = getPerspectiveTransform(quad ->
image corners)``: image 1 shows the quad region of image 0.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..data.synthetic_views import truncated_normal


@dataclass(frozen=True)
class MotionMode:
    """One mode: perspective kind/amplitudes, log2-scale range, rotation, translation."""

    name: str
    probability: float
    perspective: str | None = None  # "lr" (left-right) or "ud" (up-down)
    amplitude: float = 0.0
    shortening: float = 0.0
    log2_scale: float = 0.15
    log2_scale_min: float = 0.0  # |log2 scale| is drawn from [log2_scale_min, log2_scale]
    rotation_deg: float = 5.0  # truncated-normal sigma = rotation_deg / 2, cut at +-rotation_deg
    rotation_uniform: bool = False
    overflow: float | None = None  # translation allowed past the border (fraction)


AUTHORS_MODES = (
    MotionMode("nearest_identity", 0.15, rotation_deg=5.0, overflow=0.05),
    MotionMode("left_right_move", 0.25, perspective="lr", amplitude=0.3, shortening=0.3),
    MotionMode("up_down_move", 0.20, perspective="ud", amplitude=0.2, shortening=0.2),
    MotionMode("forward_backward_move", 0.10, log2_scale=1.0, rotation_deg=30.0, overflow=0.05),
    MotionMode("scale_move", 0.25, log2_scale=1.2),
    MotionMode("rotate_move", 0.05, rotation_deg=60.0, rotation_uniform=True),
)
"""The six modes and probabilities of the reference training recipe."""


def _wide_mix(rotation_deg: float) -> tuple[MotionMode, ...]:
    authors = tuple(replace(m, probability=m.probability * 0.5) for m in AUTHORS_MODES)
    return authors + (
        MotionMode("scale_wide", 0.25, log2_scale=2.2, log2_scale_min=0.5),
        MotionMode("rotate_wide", 0.25, rotation_deg=rotation_deg, rotation_uniform=True),
    )


MOTION_MIXES: dict[str, tuple[MotionMode, ...]] = {
    "authors": AUTHORS_MODES,
    "wide-half": _wide_mix(90.0),
    "wide-full": _wide_mix(180.0),
}
"""Named mode mixes for ``gift train --motion``. ``authors`` is the reference recipe, in
which only 5 % of the pairs turn by more than 30 deg and none zooms past 2.3x; the
``wide`` mixes keep it for half the pairs and add zooms of 2^0.5..2^2.2 (1.4x-4.6x, either
way) and uniform in-plane turns over half the circle (``gift``'s ±90 deg group) or the
full circle (``gift-r``), a quarter of the pairs each."""


def _rotate(points: np.ndarray, angle_deg: float, centre: np.ndarray) -> np.ndarray:
    t = np.deg2rad(angle_deg)
    r = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return (points - centre) @ r.T + centre


def sample_motion(
    width: int, height: int, rng: np.random.Generator, modes: tuple[MotionMode, ...] = AUTHORS_MODES
) -> tuple[np.ndarray, str]:
    """Draw a mode and a homography for a ``width`` x ``height`` image.

    Returns:
        ``(H_0to1, mode_name)`` with H mapping image-0 pixels to image-1 pixels.
    """
    probs = np.array([m.probability for m in modes])
    mode = modes[rng.choice(len(modes), p=probs / probs.sum())]
    w, h = float(width), float(height)
    corners = np.array([[0, 0], [0, h], [w, h], [w, 0]], np.float64)
    quad = corners.copy()
    if mode.perspective == "lr":
        d, ds = (
            rng.uniform(-mode.amplitude, mode.amplitude) * h,
            rng.uniform(-mode.shortening, 0) * w,
        )
        quad += np.array([[ds, d], [ds, -d], [-ds, d], [-ds, -d]])
    elif mode.perspective == "ud":
        d, ds = (
            rng.uniform(-mode.amplitude, mode.amplitude) * w,
            rng.uniform(-mode.shortening, 0) * h,
        )
        quad += np.array([[d, ds], [-d, -ds], [d, -ds], [-d, ds]])
    centre = quad.mean(axis=0)
    if mode.log2_scale_min > 0:
        log2_scale = rng.uniform(mode.log2_scale_min, mode.log2_scale) * rng.choice((-1.0, 1.0))
    else:  # the reference draw (kept as is so that earlier runs replay bit for bit)
        log2_scale = rng.uniform(-mode.log2_scale, mode.log2_scale)
    quad = (quad - centre) * 2.0**log2_scale + centre
    angle = (
        rng.uniform(-mode.rotation_deg, mode.rotation_deg)
        if mode.rotation_uniform
        else float(truncated_normal(rng, 0.0, mode.rotation_deg / 2, 1)[0])
    )
    quad = _rotate(quad, angle, centre)
    if mode.overflow is not None:
        size = np.array([w, h])
        lo = -mode.overflow * size - quad.min(axis=0)
        hi = (1 + mode.overflow) * size - quad.max(axis=0)
        # where the quad is larger than the allowed window, centre it instead
        shift = np.where(
            lo <= hi, rng.uniform(np.minimum(lo, hi), np.maximum(lo, hi)), (lo + hi) / 2
        )
        quad = quad + shift
    H = cv2.getPerspectiveTransform(quad.astype(np.float32), corners.astype(np.float32))
    return H.astype(np.float64), mode.name


def local_scale_rotation(H: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale and rotation (deg) of the local affine approximation of H at each point.

    The rotation is the angle of the polar factor of the Jacobian, in the group
    convention of :mod:`giftcli.model.group_sampling` (positive = clockwise on screen).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    p = np.hstack([pts, np.ones((len(pts), 1))])
    num = p @ H[:2].T  # (N, 2)
    den = p @ H[2]  # (N,)
    # d(num/den)/dp = (H[:2,:2] * den - num outer H[2,:2]) / den^2
    jac = (H[None, :2, :2] * den[:, None, None] - num[:, :, None] * H[None, 2, :2][:, None, :]) / (
        den[:, None, None] ** 2
    )
    scale = np.sqrt(np.abs(np.linalg.det(jac)))
    u, _, vt = np.linalg.svd(jac)
    rot = u @ vt
    angle = np.rad2deg(np.arctan2(rot[:, 1, 0], rot[:, 0, 0]))
    return scale, angle
