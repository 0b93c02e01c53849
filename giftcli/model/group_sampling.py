"""Scale x rotation group sampling: whole-image warps and the keypoints they move.

Coordinate convention (used everywhere in gift): pixel centres sit at integer
coordinates, the centre of the top-left pixel is (0, 0) and x points right, y down
(OpenCV's and hloc's convention).

A group element g = (s, theta) acts on the image as ``M = s * R(theta)`` about the
image centre, with ``R(theta) = [[cos, -sin], [sin, cos]]``: a positive angle turns
image content clockwise on screen (+x goes to +y). Each warp keeps the whole image
(its output is the bounding box of the transformed image, so nothing is cropped)
and fills the border with gray 127, which the network input normalisation maps to 0.

The bounding box is computed on the pixel *area* (corners at -0.5 and size-0.5), so
that a 90 degree rotation is an exact pixel permutation and a warp at scale 1/2 puts
each output pixel centred over a 2x2 block of input pixels. With this choice the
warp of ``rot90(I)`` at angle theta is the same array as the warp of ``I`` at
theta + 90: Lemma 1 of the paper holds up to interpolation rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BLURS = ("cumulative", "area")
"""Anti-aliasing of the scale levels: ``cumulative``, the reference's (level i blurred i
times at full resolution, the shipped gift models'), or ``area``, each level blurred
once from the image as much as area resizing would (level 0 untouched)."""

BORDER_VALUE = 127
BLUR_KERNEL = (5, 5)
BLUR_SIGMA = 1.5


@dataclass(frozen=True)
class GroupGrid:
    """The sampled group elements: ``num_scales`` scales x the listed rotations.

    Scales are ``scale_step ** i`` for i = 0..num_scales-1. ``cyclic`` says that the
    rotations cover the full circle evenly, so the rotation axis wraps around. ``blur``
    is the anti-aliasing of the scale levels (:data:`BLURS`, see :func:`warp_group`).
    """

    num_scales: int = 5
    scale_step: float = 0.5
    rotations_deg: tuple[float, ...] = (-90.0, -45.0, 0.0, 45.0, 90.0)
    cyclic: bool = False
    blur: str = "cumulative"

    def __post_init__(self) -> None:
        if self.blur not in BLURS:
            raise ValueError(f"unknown blur {self.blur!r}; choose from {list(BLURS)}")
        if self.num_scales < 1 or not self.rotations_deg:
            raise ValueError("a group grid needs at least one scale and one rotation")
        if not 0.0 < self.scale_step <= 1.0:
            raise ValueError(f"scale_step must be in (0, 1], got {self.scale_step}")
        if self.cyclic:
            steps = np.diff(np.asarray(self.rotations_deg + (self.rotations_deg[0] + 360,)))
            if not np.allclose(steps, steps[0]):
                raise ValueError("a cyclic grid needs evenly spaced rotations over 360 deg")

    @property
    def scales(self) -> tuple[float, ...]:
        return tuple(self.scale_step**i for i in range(self.num_scales))

    @property
    def rotation_step(self) -> float:
        """Degrees from one rotation of the grid to the next (360 for a single one)."""
        if len(self.rotations_deg) < 2:
            return 360.0
        return float(self.rotations_deg[1] - self.rotations_deg[0])

    @property
    def num_rotations(self) -> int:
        return len(self.rotations_deg)

    @property
    def size(self) -> int:
        return self.num_scales * self.num_rotations

    def to_dict(self) -> dict:
        d = {
            "num_scales": self.num_scales,
            "scale_step": self.scale_step,
            "rotations_deg": list(self.rotations_deg),
            "cyclic": self.cyclic,
        }
        if self.blur != "cumulative":  # manifests from before the setting stay as they were
            d["blur"] = self.blur
        return d

    @classmethod
    def from_dict(cls, d: dict) -> GroupGrid:
        return cls(
            num_scales=int(d["num_scales"]),
            scale_step=float(d["scale_step"]),
            rotations_deg=tuple(float(r) for r in d["rotations_deg"]),
            cyclic=bool(d["cyclic"]),
            blur=str(d.get("blur", "cumulative")),
        )


GIFT_GRID = GroupGrid()
"""GIFT's grid: 5 scales x 5 rotations over half a circle (-90..90 deg)."""

GIFT_R_GRID = GroupGrid(rotations_deg=tuple(-180.0 + 45.0 * j for j in range(8)), cyclic=True)
"""The rotation-cyclic grid of ``gift-r``: 5 scales x 8 rotations over the full circle."""


def group_affine(width: int, height: int, scale: float, angle_deg: float):
    """Affine map of one group element and the size of its bounding-box output.

    Returns:
        ``(A, (out_w, out_h))`` with ``A`` a 2x3 float64 matrix that maps pixel
        coordinates of the input to pixel coordinates of the warped image.
    """
    theta = np.deg2rad(angle_deg)
    c, s = np.cos(theta), np.sin(theta)
    # Snap exact multiples of 90 deg so that those warps are exact permutations.
    c, s = (round(v) if abs(v - round(v)) < 1e-12 else v for v in (c, s))
    m = scale * np.array([[c, -s], [s, c]])
    centre = np.array([width / 2.0, height / 2.0])  # in area coordinates (x + 0.5)
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    moved = (corners - centre) @ m.T
    lo, hi = moved.min(axis=0), moved.max(axis=0)
    out_w, out_h = (max(1, int(round(v))) for v in hi - lo)
    # area coords u = x + 0.5:  u' = M (u - centre) - lo   ->   x' = M x + offset
    offset = m @ (0.5 - centre) - lo - 0.5
    return np.hstack([m, offset[:, None]]), (out_w, out_h)


def warp_points(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 2x3 affine map to (N, 2) points."""
    return points @ affine[:, :2].T + affine[:, 2]


@dataclass
class GroupWarps:
    """The warped images of one input and the keypoints moved into each of them.

    ``levels`` are the scale levels of ``grid`` that were warped (all of them unless
    :func:`warp_group` was told otherwise), and ``images[k]`` and ``points[k]`` belong to
    their k-th element, scale-major: ``k = i * grid.num_rotations + rotation_index`` for
    the scale level ``levels[i]``.
    """

    grid: GroupGrid
    images: list[np.ndarray]
    affines: list[np.ndarray]
    points: list[np.ndarray]
    levels: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.levels = self.levels or tuple(range(self.grid.num_scales))


def warp_group(
    image: np.ndarray,
    keypoints: np.ndarray,
    grid: GroupGrid,
    levels: tuple[int, ...] | None = None,
) -> GroupWarps:
    """Warp an image and its keypoints by every element of ``grid`` (of its scale levels
    ``levels`` alone, when given: the others are not warped).

    With ``grid.blur == "cumulative"``, before the warps of each scale level after the
    first the working image is blurred once more (5x5, sigma 1.5) at full resolution,
    so level i is blurred i times: the anti-aliasing of the reference implementation.
    With ``"area"`` level i is the image blurred once with sigma ``sqrt((1 / s_i^2 - 1)
    / 12)`` px (a box of ``1 / s_i`` px less one pixel's own width), so that every level
    is about what ``cv2.INTER_AREA`` resizing gives, as sharp as a photo taken at that
    scale: level i of an image and level i + k of the image zoomed in by
    ``1 / scale_step ** k`` then show the same content equally sharp, which a pretrained
    backbone needs (the cumulative blur leaves every level but the first softer).

    Args:
        image: (H, W, 3) uint8 RGB image.
        keypoints: (N, 2) float keypoints in pixel-centre coordinates.
        grid: the group elements to sample.
        levels: increasing scale levels of ``grid`` to warp (default: all).
    """
    if image.ndim != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    levels = tuple(range(grid.num_scales)) if levels is None else tuple(levels)
    if not levels or list(levels) != sorted(set(levels) & set(range(grid.num_scales))):
        raise ValueError(f"levels {levels} are not increasing levels of {grid.num_scales}")
    height, width = image.shape[:2]
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 2)
    work = image
    images, affines, points = [], [], []
    for si, scale in enumerate(grid.scales[: levels[-1] + 1]):
        if si > 0 and grid.blur == "cumulative":
            work = cv2.GaussianBlur(work, BLUR_KERNEL, BLUR_SIGMA)
        if si not in levels:
            continue
        if si > 0 and grid.blur == "area":
            work = cv2.GaussianBlur(image, (0, 0), np.sqrt((1.0 / scale**2 - 1.0) / 12.0))
        for angle in grid.rotations_deg:
            affine, size = group_affine(width, height, scale, angle)
            warped = cv2.warpAffine(
                work,
                affine,
                size,
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(BORDER_VALUE,) * 3,
            )
            images.append(warped)
            affines.append(affine)
            points.append(warp_points(affine, keypoints))
    return GroupWarps(grid, images, affines, points, levels)
