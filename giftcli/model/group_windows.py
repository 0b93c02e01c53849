"""Group windows: which part of the sampled group each keypoint's embedder sees.

The embedder of a GIFT model reads a fixed-size grid of group features (5 scales x 5
rotations for ``gift``). With the ``fixed`` window (the paper) that grid is the whole
sampled group: image scales 1 .. 1/16 and rotations -90 .. 90 deg, the same for every
keypoint. With the ``detector`` window the image is sampled over a deeper pyramid
(``depth`` scales) and, for a non-cyclic embedder, the full circle of rotations; each
keypoint's window then starts at the scale its detector measured and, where the
embedder is not cyclic, is centred on the detector's orientation:

- scale: start level ``clip(round(log2(size / reference_size) / log2(1 / step)), 0,
  depth - S)``, with ``size`` OpenCV's keypoint diameter in px;
- rotation: centre ``round(-angle / rotation_step)`` steps from 0 deg, with ``angle``
  OpenCV's keypoint angle in degrees (positive angles in the group grid turn image
  content clockwise, OpenCV's angle turns the other way: hence the sign).

With ``scale_substeps`` k > 1 the pyramid also has k - 1 levels between each two of
the embedder's (k = 2: half-octave levels), so that a window starts at the nearest
1/k step and still reads levels one embedder step apart.

With ``interpolate`` the start is not rounded: the window's features are interpolated
linearly between the neighbouring whole-step windows, so that a descriptor changes
smoothly with the measured scale and angle instead of jumping between 45-degree bins.

With ``level_stride`` k > 1 the backbone runs on every k-th level of the pyramid from
the finest (and on the coarsest) alone; the levels between are filled in linearly
between those (:func:`giftcli.model.group_features.fill_levels`), their warps never made.

The ``scale`` window moves the scale window only: the rotations stay the fixed
window's (-90 .. 90 deg for ``gift``, sampled as such), for cameras that stay upright.

A keypoint without a measured scale or orientation (the grid detector, user points:
``None``, a size <= 0 or an angle < 0) gets the fixed window's start: level 0, centre
0 deg. A cyclic embedder (``gift-r``) is invariant to rotation shifts, so only its
scale window moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .group_sampling import GroupGrid, group_affine

WINDOWS = ("fixed", "scale", "detector")
"""Group windows: the paper's, scale placed by the detector, scale and rotation placed."""


@dataclass(frozen=True)
class GroupWindow:
    """How a model's embedder grid sits in the group it samples."""

    mode: str = "fixed"
    depth: int = 8
    reference_size: float = 3.0
    interpolate: bool = False
    scale_substeps: int = 1
    level_stride: int = 1

    def __post_init__(self) -> None:
        if self.mode not in WINDOWS:
            raise ValueError(f"unknown group window {self.mode!r}; choose from {list(WINDOWS)}")
        if self.reference_size <= 0:
            raise ValueError(f"reference_size must be > 0, got {self.reference_size}")
        if self.scale_substeps < 1:
            raise ValueError(f"scale_substeps must be >= 1, got {self.scale_substeps}")
        if self.level_stride < 1:
            raise ValueError(f"level_stride must be >= 1, got {self.level_stride}")

    def to_dict(self) -> dict:
        d = {
            "mode": self.mode,
            "depth": self.depth,
            "reference_size": self.reference_size,
            "interpolate": self.interpolate,
        }
        if self.scale_substeps != 1:  # manifests from before the setting stay as they were
            d["scale_substeps"] = self.scale_substeps
        if self.level_stride != 1:  # (as above)
            d["level_stride"] = self.level_stride
        return d

    def computed_levels(self, depth: int) -> tuple[int, ...]:
        """The levels of a ``depth``-level pyramid that the backbone runs on: every
        ``level_stride``-th from the finest, and the coarsest."""
        return tuple(sorted({*range(0, depth, self.level_stride), depth - 1}))

    def follows_orientation(self, embed: GroupGrid) -> bool:
        """Whether the rotation window moves with the detector's orientation (a cyclic
        embedder is invariant to rotation shifts: its window never moves)."""
        return self.mode == "detector" and not embed.cyclic

    def span(self, embed: GroupGrid) -> int:
        """Sampled levels one window covers, first to last."""
        return (embed.num_scales - 1) * self.scale_substeps + 1

    @classmethod
    def from_dict(cls, d: dict | None) -> GroupWindow:
        if not d:
            return cls()
        return cls(
            str(d["mode"]),
            int(d["depth"]),
            float(d["reference_size"]),
            bool(d.get("interpolate", False)),
            int(d.get("scale_substeps", 1)),
            int(d.get("level_stride", 1)),
        )

    def sample_grid(self, embed: GroupGrid) -> GroupGrid:
        """The group elements to warp the image by, for an embedder on ``embed``."""
        if self.mode == "fixed":
            return embed
        if self.depth < embed.num_scales:
            raise ValueError(f"window depth {self.depth} < the embedder's {embed.num_scales}")
        rotations, cyclic = embed.rotations_deg, embed.cyclic
        if self.follows_orientation(embed):
            step = rotation_step(embed)
            count = round(360.0 / step)
            rotations, cyclic = tuple(-180.0 + step * j for j in range(count)), True
        k = self.scale_substeps
        return GroupGrid(
            (self.depth - 1) * k + 1, embed.scale_step ** (1 / k), rotations, cyclic, embed.blur
        )


def rotation_step(grid: GroupGrid) -> float:
    """The even spacing of a grid's rotations in degrees (a window needs one)."""
    steps = np.diff(np.asarray(grid.rotations_deg))
    if len(steps) == 0 or not np.allclose(steps, steps[0]) or 360.0 % steps[0] > 1e-9:
        raise ValueError(f"rotations {grid.rotations_deg} are not an even divisor of 360 deg")
    return float(steps[0])


def usable_depth(width: int, height: int, grid: GroupGrid, stride: int) -> int:
    """How many of ``grid``'s scale levels give warps the CNN can still normalise."""
    for level, scale in enumerate(grid.scales):
        _, (w, h) = group_affine(width, height, scale, 0.0)
        if (w // stride) * (h // stride) < 2:
            return level
    return grid.num_scales


def window_starts(
    window: GroupWindow,
    embed: GroupGrid,
    depth: int,
    sizes: np.ndarray | None,
    angles: np.ndarray | None,
    count: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-keypoint (scale start, rotation start) positions in the sampled grid, in steps.

    Whole steps, or fractional ones with ``window.interpolate``. ``depth`` is the
    number of scale levels actually sampled (see :func:`usable_depth`); scale starts
    count sampled levels (1 / ``scale_substeps`` of an embedder step each).
    """
    scale_start = np.zeros(count, np.float64)
    rot_start = np.zeros(count, np.float64)
    if window.mode == "fixed":
        return scale_start, rot_start
    snap = (lambda x: x) if window.interpolate else np.rint
    if sizes is not None:
        sizes = np.asarray(sizes, np.float64)
        measured = sizes > 0
        octaves = np.log2(np.where(measured, sizes, 1.0) / window.reference_size)
        levels = snap(octaves / np.log2(1.0 / embed.scale_step) * window.scale_substeps)
        last = depth - window.span(embed)
        scale_start = np.where(measured, np.clip(levels, 0, last), 0.0)
    if window.follows_orientation(embed):
        step = rotation_step(embed)
        sampled = window.sample_grid(embed)
        zero = sampled.rotations_deg.index(0.0)
        centre = np.zeros(count, np.float64)
        if angles is not None:
            angles = np.asarray(angles, np.float64)
            oriented = angles >= 0
            centre = np.where(oriented, snap(-np.where(oriented, angles, 0.0) / step), 0.0)
        half = embed.num_rotations // 2
        rot_start = (zero + centre - half) % sampled.num_rotations
    return scale_start, rot_start


def _gather(feats: torch.Tensor, s0, r0, embed: GroupGrid, scale_stride: int):
    n, _, _, r_all = feats.shape
    s_idx = s0[:, None] + scale_stride * torch.arange(embed.num_scales, device=feats.device)
    r_idx = (r0[:, None] + torch.arange(embed.num_rotations, device=feats.device)) % r_all
    rows = torch.arange(n, device=feats.device)[:, None, None]
    return feats.permute(0, 2, 3, 1)[rows, s_idx[:, :, None], r_idx[:, None, :]]


def select_windows(
    feats: torch.Tensor,
    scale_start: torch.Tensor,
    rot_start: torch.Tensor,
    embed: GroupGrid,
    scale_stride: int = 1,
) -> torch.Tensor:
    """Each keypoint's (S, R) window out of (N, C, S', R') sampled group features.

    The window reads every ``scale_stride``-th sampled level (the window's
    ``scale_substeps``). Whole-step starts gather; fractional ones interpolate
    bilinearly between the four neighbouring whole-step windows. Rotations wrap around
    (the sampled grid covers the full circle); scale windows never leave the sampled
    levels (starts are clipped).
    """
    s_lo, r_lo = scale_start.floor(), rot_start.floor()
    ws = (scale_start - s_lo).to(feats.dtype)[:, None, None, None]
    wr = (rot_start - r_lo).to(feats.dtype)[:, None, None, None]
    s_lo, r_lo = s_lo.long(), r_lo.long()
    s_hi = (s_lo + 1).clamp(max=feats.shape[2] - (embed.num_scales - 1) * scale_stride - 1)
    k = scale_stride
    picked = _gather(feats, s_lo, r_lo, embed, k)
    if bool((ws > 0).any() or (wr > 0).any()):
        picked = (
            (1 - ws) * (1 - wr) * picked
            + (1 - ws) * wr * _gather(feats, s_lo, r_lo + 1, embed, k)
            + ws * (1 - wr) * _gather(feats, s_hi, r_lo, embed, k)
            + ws * wr * _gather(feats, s_hi, r_lo + 1, embed, k)
        )
    return picked.permute(0, 3, 1, 2)
