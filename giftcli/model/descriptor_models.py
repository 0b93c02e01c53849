"""Learned descriptor models (GIFT, GIFT-R, GIFT-XF, VCNN) built from their architectures."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from ..runtime.thread_jobs import JobPlan, job_slots, map_jobs, run_plans
from .group_features import group_features_plan, sample_feature_map
from .group_sampling import warp_group
from .group_windows import select_windows, usable_depth, window_starts
from .keypoint_patches import patch_plan
from .model_settings import GROUP_KIND, ModelSettings
from .networks import BilinearGroupEmbedder, VanillaCNN, l2_normalize
from .xfeat import XFEAT, XFeatBackbone, image_descriptors

KEYPOINT_CHUNK = 4096
"""Keypoints embedded per group-CNN pass at most: bounds memory for dense keypoint sets
(fewer when that gives each job slot a chunk, :func:`giftcli.runtime.thread_jobs.job_slots`)."""


def as_numpy(value: torch.Tensor | None) -> np.ndarray | None:
    """A model input as the numpy array its OpenCV stages read (None stays None)."""
    return None if value is None else value.detach().cpu().numpy()


def model_inputs(
    image: np.ndarray,
    keypoints: np.ndarray,
    sizes: np.ndarray | None = None,
    angles: np.ndarray | None = None,
) -> tuple[torch.Tensor | None, ...]:
    """A numpy image and its keypoints (sizes, angles) as the tensors a model's
    ``forward`` takes: (H, W, 3) uint8, (N, 2) float32, (N,), (N,)."""

    def tensor(array: np.ndarray | None, dtype: type | None = None) -> torch.Tensor | None:
        return None if array is None else torch.from_numpy(np.ascontiguousarray(array, dtype))

    return tensor(image), tensor(keypoints, np.float32), tensor(sizes), tensor(angles)


def trains(module: nn.Module) -> bool:
    """Whether a pass through ``module`` now builds a graph for its weights (grad is on
    and some of them take it); frozen backbones run without, their jobs in threads."""
    return torch.is_grad_enabled() and any(p.requires_grad for p in module.parameters())


@dataclass
class PartFeatures:
    """What a group model reads at N keypoints before :meth:`GIFTModel.join`: the patches'
    features, the whole image's, and each keypoint's group window (the group CNNs'
    input). Indexing takes the same keypoints of all three (as training mines them)."""

    patch: torch.Tensor  # (N, Cp); Cp = 0 without a patch reading
    image: torch.Tensor  # (N, Ci); Ci = 0 without an image share
    window: torch.Tensor  # (N, C, S, R)

    def __getitem__(self, index: slice | torch.Tensor) -> PartFeatures:
        return PartFeatures(self.patch[index], self.image[index], self.window[index])


class LearnedModel(nn.Module):
    """What every learned model has: its settings and one compute precision."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__()
        self.settings = settings
        self.compute_dtype = torch.float32

    def set_precision(self, dtype: torch.dtype) -> LearnedModel:
        """Compute in ``dtype`` (float32 or bfloat16) from now on; descriptors stay float32."""
        self.compute_dtype = dtype
        return self


class GIFTModel(LearnedModel):
    """Vanilla CNN over the group warps, then the bilinear group embedder (after the
    backbone's features on keypoint patches, with a :class:`PatchReading`, and on the
    whole image, with an ``image_share``).

    The parts and their cosine shares: the patch (``patch.share``), the whole image
    (``image_share``) and the group embedding (the rest), joined by :meth:`join`. The
    compute precision is :attr:`compute_dtype`, set once by :meth:`set_precision`.
    """

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__(settings)
        self.grid = settings.grid
        self.extractor = (
            XFeatBackbone()
            if settings.backbone == XFEAT
            else VanillaCNN(settings.cnn_channels, settings.cnn_pool_after)
        )
        self.embedder = (
            BilinearGroupEmbedder(
                self.extractor.out_channels,
                settings.alpha,
                settings.beta,
                settings.grid.cyclic,
                settings.centre_share,
            )
            if settings.embeds
            else None
        )
        self.patch_extractor = (
            XFeatBackbone() if settings.patch is not None and settings.patch.blocks else None
        )
        """The patches' own copy of the backbone (``patch.blocks`` trained for patches)."""
        patch_dim = self.extractor.out_channels if settings.patch else 0
        image_dim = self.extractor.out_channels if settings.image_share else 0
        centres = len(settings.centre_sizes) * self.extractor.out_channels
        group_dim = self.embedder.out_dim if self.embedder else centres
        self.dim = patch_dim + image_dim + group_dim

    def forward(
        self,
        image: torch.Tensor,
        keypoints: torch.Tensor,
        sizes: torch.Tensor | None = None,
        angles: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(H, W, 3) uint8 RGB + (N, 2) keypoints -> (N, D) float32 unit descriptors.

        ``sizes``/``angles`` (OpenCV's keypoint diameter and angle) place the
        ``detector`` group windows and the keypoint patches (a keypoint without a
        measured size gets the window's reference size). Differentiable in the weights
        that require grad when grad is enabled; without grad the group CNNs run in
        thread jobs over chunks of keypoints.
        """
        parts = self.read_parts(image, keypoints, sizes, angles)
        return self.join(parts, in_jobs=not torch.is_grad_enabled())

    def read_parts(
        self,
        image: torch.Tensor,
        keypoints: torch.Tensor,
        sizes: torch.Tensor | None = None,
        angles: torch.Tensor | None = None,
        batched: bool = True,
    ) -> PartFeatures:
        """Every part's features at the keypoints, not yet joined (the arguments as for
        :meth:`forward`; ``batched``: the warps in batches, else one by one)."""
        image_np, xy = as_numpy(image), as_numpy(keypoints)
        sizes_np, angles_np = as_numpy(sizes), as_numpy(angles)
        device = next(self.parameters()).device
        windows = self.window_plan(image_np, xy, sizes_np, angles_np, batched)
        patches = self.patch_plan(image_np, xy, sizes_np, angles_np)
        if self.patch_trains:
            with torch.no_grad():
                window = windows.run(device)
            patch = patches.run(device)
        else:  # one run: the stages' jobs overlap
            with torch.no_grad():
                patch, window = run_plans([patches, windows], device)
        return PartFeatures(patch, self.image_part(image_np, xy), window.to(self.compute_dtype))

    def window_features(
        self,
        image: np.ndarray,
        keypoints: np.ndarray,
        sizes: np.ndarray | None,
        angles: np.ndarray | None,
        batched: bool = True,
    ) -> torch.Tensor:
        """(N, C, S, R) float32 group features of each keypoint's window; with
        ``centre_references``, (N, C, K, R): row k the first scale of the window placed
        with the k-th reference size. Without grad (the warps' backbone is frozen here)."""
        with torch.no_grad():
            plan = self.window_plan(image, keypoints, sizes, angles, batched)
            return plan.run(next(self.parameters()).device)

    def window_plan(
        self,
        image: np.ndarray,
        keypoints: np.ndarray,
        sizes: np.ndarray | None,
        angles: np.ndarray | None,
        batched: bool = True,
    ) -> JobPlan[torch.Tensor]:
        """:meth:`window_features` as a :class:`~giftcli.runtime.thread_jobs.JobPlan` (the
        warps made now, the backbone's batches its jobs)."""
        device = next(self.parameters()).device
        window = self.settings.window
        grid = window.sample_grid(self.grid)
        levels = None
        if window.mode != "fixed":
            height, width = image.shape[:2]
            depth = usable_depth(width, height, grid, self.extractor.stride)
            grid = replace(grid, num_scales=max(depth, window.span(self.grid)))
            levels = window.computed_levels(grid.num_scales)
        warps = warp_group(image, keypoints, grid, levels)
        cnn = group_features_plan(self.extractor, warps, device, batched, self.compute_dtype)

        def finish(results: list[torch.Tensor]) -> torch.Tensor:
            gfeats = cnn.finish(results)
            if window.mode == "fixed":
                return gfeats
            windows = []
            for reference in self.settings.centre_sizes:
                placed = replace(window, reference_size=reference)
                starts = window_starts(
                    placed, self.grid, grid.num_scales, sizes, angles, len(gfeats)
                )
                scale_start, rot_start = (torch.from_numpy(x).to(device) for x in starts)
                windows.append(
                    select_windows(gfeats, scale_start, rot_start, self.grid, window.scale_substeps)
                )
            if not self.settings.centre_references:
                return windows[0]
            return torch.cat([w[:, :, :1] for w in windows], dim=2)

        return JobPlan(cnn.jobs, finish)

    def patch_part(
        self,
        image: np.ndarray,
        keypoints: np.ndarray,
        sizes: np.ndarray | None,
        angles: np.ndarray | None,
    ) -> torch.Tensor:
        """(N, C) features on keypoint patches; (N, 0) without a patch reading;
        differentiable in the patch backbone's weights that take grad.

        A keypoint without a measured size gets the window's reference size; patches turn
        with the detected angles iff the rotation window follows them.
        """
        with torch.set_grad_enabled(self.patch_trains):
            plan = self.patch_plan(image, keypoints, sizes, angles)
            return plan.run(next(self.parameters()).device)

    def patch_plan(
        self,
        image: np.ndarray,
        keypoints: np.ndarray,
        sizes: np.ndarray | None,
        angles: np.ndarray | None,
    ) -> JobPlan[torch.Tensor]:
        """:meth:`patch_part` as a :class:`~giftcli.runtime.thread_jobs.JobPlan`."""
        reading = self.settings.patch
        if reading is None:
            device = next(self.parameters()).device
            return JobPlan([], lambda _: torch.zeros(len(keypoints), 0, device=device))
        window = self.settings.window
        diameters = np.full(len(keypoints), window.reference_size, np.float32)
        if sizes is not None:
            diameters = np.where(sizes > 0, sizes, diameters)
        turned = angles if self.patches_turn else None
        backbone = self.patch_extractor or self.extractor
        return patch_plan(
            backbone, image, keypoints, diameters, turned, reading, self.compute_dtype
        )

    @property
    def patch_trains(self) -> bool:
        """Whether a patch reading now builds a graph for its backbone's weights."""
        return self.settings.patch is not None and trains(self.patch_extractor or self.extractor)

    @property
    def patches_turn(self) -> bool:
        """Whether the keypoint patches turn with the detected angles (iff the rotation
        window follows them)."""
        return self.settings.window.follows_orientation(self.grid)

    def image_part(self, image: np.ndarray, keypoints: np.ndarray) -> torch.Tensor:
        """(N, C) features of the warps' backbone on the whole image at the keypoints
        (:func:`giftcli.model.xfeat.image_descriptors`); (N, 0) without an image share."""
        device = next(self.parameters()).device
        if not self.settings.image_share:
            return torch.zeros(len(keypoints), 0, device=device)
        if len(keypoints) == 0:
            return torch.zeros(0, self.extractor.out_channels, device=device)
        return image_descriptors(self.extractor.net, image, keypoints)

    def join(self, parts: PartFeatures, in_jobs: bool = False) -> torch.Tensor:
        """The descriptor: the patch and image features before the group embedding of
        the windows, at their cosine shares (the embedding has the rest). ``in_jobs``
        embeds chunks of keypoints in thread jobs (inference). Without group CNNs the
        windows' centre feature stands in for the embedding."""
        window = parts.window
        if self.embedder is None:  # the centre at each reference size, equal shares
            count = len(self.settings.centre_sizes)
            centres = l2_normalize(window[:, :, :count, window.shape[3] // 2].float(), dim=1)
            embedded = centres.transpose(1, 2).flatten(1) / count**0.5
        elif in_jobs:
            device = window.device
            chunk = min(KEYPOINT_CHUNK, max(1, -(-len(window) // job_slots(device))))
            chunks = map_jobs(self.embedder, window.split(chunk), device)
            embedded = torch.cat(chunks) if chunks else window.new_zeros(0, self.embedder.out_dim)
        else:
            embedded = self.embedder(window)
        patch_share = self.settings.patch.share if parts.patch.shape[1] else 0.0
        image_share = self.settings.image_share
        if not patch_share and not image_share:
            return embedded
        rest = 1.0 - patch_share - image_share
        shares = [patch_share**0.5 * parts.patch, image_share**0.5 * parts.image]
        return torch.cat([*shares, rest**0.5 * embedded], dim=1)


class VCNNModel(LearnedModel):
    """The paper's VCNN baseline: one CNN pass, descriptors read off its feature map."""

    def __init__(self, settings: ModelSettings) -> None:
        super().__init__(settings)
        self.extractor = VanillaCNN(settings.cnn_channels, settings.cnn_pool_after)
        self.dim = self.extractor.out_channels

    def forward(
        self,
        image: torch.Tensor,
        keypoints: torch.Tensor,
        sizes: torch.Tensor | None = None,
        angles: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(H, W, 3) uint8 RGB + (N, 2) keypoints -> (N, D) float32 unit descriptors
        (``sizes``/``angles`` are accepted for a uniform interface and not used)."""
        if len(keypoints) == 0:
            return torch.zeros(0, self.dim, device=next(self.parameters()).device)
        return cnn_descriptors(
            self.extractor, as_numpy(image), as_numpy(keypoints), self.compute_dtype
        )


def cnn_descriptors(
    cnn: VanillaCNN, image: np.ndarray, keypoints: np.ndarray, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """(N, C) L2-normalised descriptors read off one CNN pass at the keypoints (with grad)."""
    device = next(cnn.parameters()).device
    fmap = cnn.read_images(torch.from_numpy(np.ascontiguousarray(image[None])).to(device), dtype)
    pts = torch.as_tensor(np.asarray(keypoints), dtype=torch.float32, device=device)
    return l2_normalize(sample_feature_map(fmap, pts[None], cnn.stride)[0])


def build_model(settings: ModelSettings) -> GIFTModel | VCNNModel:
    """A fresh (randomly initialised) model with the given architecture."""
    return GIFTModel(settings) if settings.kind == GROUP_KIND else VCNNModel(settings)
