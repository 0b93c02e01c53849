"""Keypoint patches: the backbone's feature read off a patch cut to each keypoint's frame.

A group window reads the backbone on warps of the whole image, so its features carry the
whole image's context: under a zoom into a crop, the context a keypoint's feature sees
changes although the keypoint does not. A :class:`PatchReading` bounds that context: each
keypoint gets a ``size`` x ``size`` patch covering ``extent`` times its detected diameter,
turned to its detected orientation (or upright), cut from a Gaussian pyramid level no finer
than the patch's sampling (so nothing aliases); the backbone (or a copy of it trained for
patches) runs on the patches and its feature at each patch's centre is the keypoint's.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from ..runtime.thread_jobs import JobPlan, job_slots
from .networks import l2_normalize

PATCH_MULTIPLE = 32
"""Patch sides are multiples of this (XFeat's input multiple: no padding inside a patch)."""

PATCH_BATCH = 256
"""Patches per backbone pass at most: bounds memory for dense keypoint sets (fewer when
that gives each job slot a batch: the passes, cutting included, run side by side in
threads, :mod:`giftcli.runtime.thread_jobs`)."""


@dataclass(frozen=True)
class PatchReading:
    """How a model reads its backbone on keypoint patches, and the cosine share it gets.

    ``blocks`` names blocks of a copy of the backbone that reads the patches alone,
    trained here to give on a patch what the published backbone gives on the whole image
    (giftcli/training/distillation.py); none: the patches read the model's backbone.
    """

    size: int = 64
    extent: float = 8.0
    share: float = 0.5
    blocks: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.size < PATCH_MULTIPLE or self.size % PATCH_MULTIPLE:
            raise ValueError(f"patch size must be a multiple of {PATCH_MULTIPLE}, got {self.size}")
        if self.extent <= 0:
            raise ValueError(f"patch extent must be > 0, got {self.extent}")
        if not 0.0 < self.share < 1.0:
            raise ValueError(f"patch share must be in (0, 1), got {self.share}")

    def to_dict(self) -> dict:
        d = {"size": self.size, "extent": self.extent, "share": self.share}
        if self.blocks:  # manifests from before the setting stay as they were
            d["blocks"] = list(self.blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict | None) -> PatchReading | None:
        if not d:
            return None
        blocks = tuple(str(b) for b in d.get("blocks", ()))
        return cls(int(d["size"]), float(d["extent"]), float(d["share"]), blocks)


def gray_pyramid(image: np.ndarray, smallest: int) -> list[np.ndarray]:
    """The image's channel mean in [0, 1] (XFeat's grey), halved until a side is below
    ``smallest`` px; pixel ``(i, j)`` of level ``l`` sits at ``2**l (i, j)`` in the image."""
    levels = [image.astype(np.float32).mean(axis=2) / 255.0]
    while min(levels[-1].shape) >= 2 * smallest:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def keypoint_patches(
    image: np.ndarray,
    xy: np.ndarray,
    diameters: np.ndarray,
    angles_deg: np.ndarray | None,
    reading: PatchReading,
) -> np.ndarray:
    """(N, size, size) float32 grey patches in [0, 1], one per keypoint (:func:`cut_patches`
    from the image's :func:`gray_pyramid`).
    """
    pyramid = gray_pyramid(image, reading.size // 4)
    return cut_patches(pyramid, xy, diameters, angles_deg, reading)


def cut_patches(
    pyramid: list[np.ndarray],
    xy: np.ndarray,
    diameters: np.ndarray,
    angles_deg: np.ndarray | None,
    reading: PatchReading,
) -> np.ndarray:
    """(N, size, size) float32 grey patches in [0, 1], one per keypoint, from the
    image's :func:`gray_pyramid` (its smallest side at least ``size / 4``).

    Patch pixel (u, v) (centre at ((size - 1) / 2, (size - 1) / 2)) maps to the image
    point ``xy + f R(angle) ((u, v) - centre)``, with ``f = extent * diameter / size``
    image pixels per patch pixel and ``R`` the rotation by OpenCV's keypoint angle (none
    when ``angles_deg`` is None or an angle is negative: no orientation). It is read
    bilinearly from the finest pyramid level whose pixels are at most ``f`` wide;
    outside the image the border is mirrored.
    """
    size = reading.size
    out = np.empty((len(xy), size, size), np.float32)
    if len(xy) == 0:
        return out
    half = (size - 1) / 2.0
    for i, ((x, y), diameter) in enumerate(zip(xy, diameters, strict=True)):
        f = reading.extent * float(diameter) / size
        level = min(max(0, math.floor(math.log2(f))), len(pyramid) - 1)
        scale = 2.0**level
        f /= scale
        angle = -1.0 if angles_deg is None else float(angles_deg[i])
        theta = math.radians(angle) if angle >= 0 else 0.0
        c, s = f * math.cos(theta), f * math.sin(theta)
        cx, cy = x / scale, y / scale  # pyrDown keeps every other pixel centre
        affine = np.array([[c, -s, cx - (c - s) * half], [s, c, cy - (s + c) * half]], np.float32)
        out[i] = cv2.warpAffine(
            pyramid[level],
            affine,
            (size, size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT_101,
        )
    return out


def patch_features(
    backbone: nn.Module,
    image: np.ndarray,
    xy: np.ndarray,
    diameters: np.ndarray,
    angles_deg: np.ndarray | None,
    reading: PatchReading,
    grad: bool = False,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(N, C) unit features: ``backbone`` (an :class:`giftcli.model.xfeat.XFeatBackbone`)
    at the centre of each keypoint's patch (the mean of the four map cells around it),
    on the backbone's device, computed in ``dtype``; with ``grad``, differentiable in its
    trainable weights."""
    device = next(backbone.parameters()).device
    with torch.set_grad_enabled(grad):  # batches side by side in threads, without grad
        return patch_plan(backbone, image, xy, diameters, angles_deg, reading, dtype).run(device)


def patch_plan(
    backbone: nn.Module,
    image: np.ndarray,
    xy: np.ndarray,
    diameters: np.ndarray,
    angles_deg: np.ndarray | None,
    reading: PatchReading,
    dtype: torch.dtype = torch.float32,
) -> JobPlan[torch.Tensor]:
    """:func:`patch_features` as a :class:`~giftcli.runtime.thread_jobs.JobPlan`: one job
    per batch of patches (cut and read), run in the caller's grad mode."""
    device = next(backbone.parameters()).device
    size = min(PATCH_BATCH, max(1, -(-len(xy) // job_slots(device))))  # a batch per slot
    pyramid = gray_pyramid(image, reading.size // 4)

    def centre_features(start: int) -> torch.Tensor:
        part = slice(start, start + size)
        turns = None if angles_deg is None else angles_deg[part]
        patches = cut_patches(pyramid, xy[part], diameters[part], turns, reading)
        cells = backbone.read_gray(torch.from_numpy(patches).to(device)[:, None], dtype, True)
        return l2_normalize(cells.mean((2, 3)))

    def finish(out: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(out) if out else torch.zeros(0, backbone.out_channels, device=device)

    starts = range(0, len(xy), size)
    return JobPlan([functools.partial(centre_features, start) for start in starts], finish)
