"""Group features: the vanilla CNN run on every warp, sampled at the warped keypoints.

Feature-sampling convention (the one place it is defined): a feature map of stride
``t`` has its cell j centred over input pixels ``t*j .. t*j + t-1``, i.e. at pixel
coordinate ``t*j + (t-1)/2``. A keypoint at pixel x therefore sits at feature index
``x_f = (x + 0.5) / t - 0.5`` and is read by bilinear interpolation there
(``grid_sample`` with ``align_corners=False`` and border padding, whose normalised
coordinate ``2 (x_f + 0.5) / W_f - 1`` is that same position).
"""

from __future__ import annotations

import functools
import itertools
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F

from ..runtime.thread_jobs import JobPlan
from .group_sampling import GroupGrid, GroupWarps, warp_group
from .networks import VanillaCNN


def sample_feature_map(fmap: torch.Tensor, points: torch.Tensor, stride: int) -> torch.Tensor:
    """Bilinearly sample a (B, C, Hf, Wf) map at (B, N, 2) pixel points -> (B, N, C)."""
    hf, wf = fmap.shape[-2:]
    size = points.new_tensor([wf * stride, hf * stride])
    grid = (2.0 * (points + 0.5) / size - 1.0).unsqueeze(1)  # (B, 1, N, 2)
    out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, :, 0].transpose(1, 2)


def fill_levels(feats: torch.Tensor, levels: tuple[int, ...]) -> None:
    """Fill in, in place, the scale levels of ``feats`` (levels on axis 0) that are not in
    ``levels``: a level between two of them linear in the level index between theirs
    (``levels`` increasing, from the first level to the last)."""
    depth = len(feats)
    if levels[0] != 0 or levels[-1] != depth - 1:
        raise ValueError(f"levels {levels} do not span the {depth} levels to fill")
    for lo, hi in itertools.pairwise(levels):
        for level in range(lo + 1, hi):
            feats[level] = torch.lerp(feats[lo], feats[hi], (level - lo) / (hi - lo))


def _run_cnn(
    cnn: VanillaCNN, images: list[np.ndarray], device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    return cnn.read_images(torch.from_numpy(np.stack(images)).to(device), dtype)


def group_features_from_warps(
    cnn: VanillaCNN,
    warps: GroupWarps,
    device: torch.device,
    batched: bool = True,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Run the CNN over prepared warps and sample it at their keypoints (differentiable);
    the scale levels that were not warped (:attr:`GroupWarps.levels`) are filled in
    between those that were (:func:`fill_levels`).

    Warps that share an output size (at each scale, the +-90, the +-45 and the 0
    degree warps) go through the CNN as one batch, the batches side by side in
    threads on the CPU (:mod:`giftcli.runtime.thread_jobs`); ``batched=False`` runs
    the reference way, one batch-1 pass per group element (same result). ``dtype`` is
    the precision the CNN computes in; the features are float32 either way.

    Returns:
        (N, C, S, R) float32 tensor on ``device``: scale on axis 2, rotation on axis 3.
    """
    return group_features_plan(cnn, warps, device, batched, dtype).run(device)


def group_features_plan(
    cnn: VanillaCNN,
    warps: GroupWarps,
    device: torch.device,
    batched: bool = True,
    dtype: torch.dtype = torch.float32,
) -> JobPlan[torch.Tensor]:
    """:func:`group_features_from_warps` as a :class:`~giftcli.runtime.thread_jobs.JobPlan`:
    one job per batch of warps, largest first."""
    grid = warps.grid
    n = len(warps.points[0])
    channels = cnn.out_channels
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k, img in enumerate(warps.images):
        groups[img.shape[:2] if batched else (k, k)].append(k)
    batches = list(groups.values()) if n else []

    def run(members: list[int]) -> torch.Tensor:
        fmap = _run_cnn(cnn, [warps.images[k] for k in members], device, dtype)
        pts = torch.from_numpy(np.stack([warps.points[k] for k in members])).float().to(device)
        return sample_feature_map(fmap, pts, cnn.stride)

    def finish(results: list[torch.Tensor]) -> torch.Tensor:
        if n == 0:
            return torch.zeros(0, channels, grid.num_scales, grid.num_rotations, device=device)
        # one (S, R, C, N) buffer, viewed as (N, C, S, R): each element's (N, C) is a
        # transposed view of a contiguous (C, N), copied in as whole rows
        feats = torch.empty(grid.num_scales, grid.num_rotations, channels, n, device=device)
        for members, batch in zip(batches, results, strict=True):
            for k, f in zip(members, batch, strict=True):
                level, rotation = divmod(k, grid.num_rotations)
                feats[warps.levels[level], rotation] = f.t()
        fill_levels(feats, warps.levels)
        return feats.permute(3, 2, 0, 1)

    return JobPlan([functools.partial(run, members) for members in batches], finish)


@torch.no_grad()
def compute_group_features(
    cnn: VanillaCNN,
    image: np.ndarray,
    keypoints: np.ndarray,
    grid: GroupGrid,
    device: torch.device,
    batched: bool = True,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Group features of each keypoint of an (H, W, 3) uint8 RGB image.

    Args:
        cnn: the vanilla CNN (extractor).
        image: (H, W, 3) uint8 RGB.
        keypoints: (N, 2) pixel-centre coordinates.
        grid: group elements to sample.
        device: where the CNN runs.
        batched: batch same-size warps (see :func:`group_features_from_warps`).
        dtype: the precision the CNN computes in (float32 or bfloat16).

    Returns:
        (N, C, S, R) float32 tensor on ``device``: scale on axis 2, rotation on axis 3.
    """
    warps = warp_group(image, keypoints, grid)
    return group_features_from_warps(cnn, warps, device, batched, dtype)
