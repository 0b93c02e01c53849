"""Learned descriptor models (GIFT, GIFT-R, GIFT-XF, VCNN) built from their architectures."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from ..runtime.thread_jobs import job_slots, map_jobs
from .group_features import compute_group_features, sample_feature_map
from .group_sampling import GroupGrid
from .group_windows import GroupWindow, select_windows, usable_depth, window_starts
from .keypoint_patches import PatchReading, patch_features
from .networks import BilinearGroupEmbedder, VanillaCNN, l2_normalize, normalize_image
from .xfeat import DESCRIPTOR_BLOCKS, XFEAT, XFeatBackbone, image_descriptors

GROUP_KIND, PLAIN_KIND = "gift", "vcnn"
"""The two kinds of model (:attr:`ModelSettings.kind`), as manifests record them."""

BACKBONES = ("cnn", XFEAT)
"""The networks a GIFT model can run on its warps (:attr:`ModelSettings.backbone`)."""

KEYPOINT_CHUNK = 4096
"""Keypoints embedded per group-CNN pass at most: bounds memory for dense keypoint sets
(fewer when that gives each job slot a chunk, :func:`giftcli.runtime.thread_jobs.job_slots`)."""


@dataclass(frozen=True)
class ModelSettings:
    """Architecture of a learned descriptor; stored with its weights in the manifest.

    ``kind`` is ``"gift"`` (group features + group CNNs + bilinear pooling) or
    ``"vcnn"`` (a plain CNN feature map sampled at the keypoints). ``grid`` is the
    embedder's group grid and ``window`` where it sits in the sampled group
    (giftcli/model/group_windows.py). ``backbone`` is the network run on every warp:
    ``"cnn"``, gift's own vanilla CNN (``cnn_channels``, ``cnn_pool_after``, trained by
    stage 1), or ``"xfeat"``, XFeat's pretrained descriptor map (giftcli/model/xfeat.py),
    frozen and shipped apart from the group CNNs. ``centre_share`` puts the backbone's
    own feature at each keypoint's group element beside the embedding
    (:class:`giftcli.model.networks.BilinearGroupEmbedder`; 0: the embedding alone).
    ``patch`` puts the backbone's feature on a patch cut to each keypoint's frame in
    front of all that, with the cosine share it names (giftcli/model/keypoint_patches.py;
    read by the backbone, or by a copy of it whose ``patch.blocks`` were trained for
    patches). ``image_share`` puts, after the patch, the pretrained backbone's own
    feature on the whole upright image at its native resolution (what the ``xfeat``
    descriptor is) at that share; the group embedding has what the two leave.
    ``tuned_blocks`` names blocks of a pretrained backbone that were trained here beside
    the group CNNs (:data:`giftcli.model.xfeat.DESCRIPTOR_BLOCKS`): the model's weights
    file carries them, and they replace the published ones.
    """

    kind: str
    cnn_channels: tuple[int, ...]
    cnn_pool_after: tuple[int, ...]
    grid: GroupGrid | None = None
    alpha: int = 8
    beta: int = 16
    window: GroupWindow = GroupWindow()
    backbone: str = "cnn"
    centre_share: float = 0.0
    patch: PatchReading | None = None
    tuned_blocks: tuple[str, ...] = ()
    image_share: float = 0.0

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose from {list(BACKBONES)}")
        if not 0.0 <= self.centre_share < 1.0:
            raise ValueError(f"centre_share must be in [0, 1), got {self.centre_share}")
        if self.patch is not None and self.kind != GROUP_KIND:
            raise ValueError(f"a patch reading needs a 'gift' model, not {self.kind!r}")
        patch_blocks = self.patch.blocks if self.patch else ()
        on_pretrained = self.kind == GROUP_KIND and self.pretrained_backbone
        if self.tuned_blocks and not on_pretrained:
            raise ValueError("tuned backbone blocks need a 'gift' model on a pretrained backbone")
        if patch_blocks and not on_pretrained:
            raise ValueError("a patch backbone's blocks need a 'gift' model on a pretrained one")
        unknown = sorted(set(self.tuned_blocks + patch_blocks) - set(DESCRIPTOR_BLOCKS))
        if unknown:
            raise ValueError(f"unknown backbone blocks {unknown}; choose from {DESCRIPTOR_BLOCKS}")
        if not 0.0 <= self.image_share < 1.0:
            raise ValueError(f"image_share must be in [0, 1), got {self.image_share}")
        if self.image_share and not on_pretrained:
            raise ValueError("an image share needs a 'gift' model on a pretrained backbone")
        if (self.patch.share if self.patch else 0.0) + self.image_share >= 1.0:
            raise ValueError("the patch and image shares leave nothing to the group embedding")

    @property
    def pretrained_backbone(self) -> bool:
        """Whether the warps' network comes pretrained from elsewhere (not trained here)."""
        return self.backbone != "cnn"

    def to_dict(self) -> dict:
        d = {
            "kind": self.kind,
            "cnn_channels": list(self.cnn_channels),
            "cnn_pool_after": list(self.cnn_pool_after),
        }
        if self.kind == GROUP_KIND:
            d.update(grid=self.grid.to_dict(), alpha=self.alpha, beta=self.beta)
            d["window"] = self.window.to_dict()
            if self.centre_share:  # manifests from before the setting stay as they were
                d["centre_share"] = self.centre_share
            if self.patch is not None:
                d["patch"] = self.patch.to_dict()
        if self.backbone != "cnn":  # manifests from before the setting stay as they were
            d["backbone"] = self.backbone
        if self.tuned_blocks:
            d["tuned_blocks"] = list(self.tuned_blocks)
        if self.image_share:
            d["image_share"] = self.image_share
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelSettings:
        kind = d.get("kind")
        if kind not in (GROUP_KIND, PLAIN_KIND):
            raise ValueError(f"unknown model kind {kind!r}; expected 'gift' or 'vcnn'")
        return cls(
            kind=kind,
            cnn_channels=tuple(int(c) for c in d["cnn_channels"]),
            cnn_pool_after=tuple(int(p) for p in d["cnn_pool_after"]),
            grid=GroupGrid.from_dict(d["grid"]) if kind == GROUP_KIND else None,
            alpha=int(d.get("alpha", 8)),
            beta=int(d.get("beta", 16)),
            window=GroupWindow.from_dict(d.get("window")),
            backbone=str(d.get("backbone", "cnn")),
            centre_share=float(d.get("centre_share", 0.0)),
            patch=PatchReading.from_dict(d.get("patch")),
            tuned_blocks=tuple(str(b) for b in d.get("tuned_blocks", ())),
            image_share=float(d.get("image_share", 0.0)),
        )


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
        self.embedder = BilinearGroupEmbedder(
            self.extractor.out_channels,
            settings.alpha,
            settings.beta,
            settings.grid.cyclic,
            settings.centre_share,
        )
        self.patch_extractor = (
            XFeatBackbone() if settings.patch is not None and settings.patch.blocks else None
        )
        """The patches' own copy of the backbone (``patch.blocks`` trained for patches)."""
        patch_dim = self.extractor.out_channels if settings.patch else 0
        image_dim = self.extractor.out_channels if settings.image_share else 0
        self.dim = patch_dim + image_dim + self.embedder.out_dim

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
        with torch.set_grad_enabled(trains(self.extractor)):
            window = self.window_features(image_np, xy, sizes_np, angles_np, batched)
        return PartFeatures(
            self.patch_part(image_np, xy, sizes_np, angles_np),
            self.image_part(image_np, xy),
            window.to(self.compute_dtype),
        )

    def window_features(
        self,
        image: np.ndarray,
        keypoints: np.ndarray,
        sizes: np.ndarray | None,
        angles: np.ndarray | None,
        batched: bool = True,
    ) -> torch.Tensor:
        """(N, C, S, R) float32 group features of each keypoint's window."""
        device = next(self.parameters()).device
        window = self.settings.window
        grid = window.sample_grid(self.grid)
        if window.mode != "fixed":
            height, width = image.shape[:2]
            depth = usable_depth(width, height, grid, self.extractor.stride)
            grid = replace(grid, num_scales=max(depth, window.span(self.grid)))
        dtype = self.compute_dtype
        gfeats = compute_group_features(
            self.extractor, image, keypoints, grid, device, batched, dtype
        )
        if window.mode == "fixed":
            return gfeats
        scale_start, rot_start = window_starts(
            window, self.grid, grid.num_scales, sizes, angles, len(gfeats)
        )
        return select_windows(
            gfeats,
            torch.from_numpy(scale_start).to(device),
            torch.from_numpy(rot_start).to(device),
            self.grid,
            window.scale_substeps,
        )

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
        reading = self.settings.patch
        if reading is None:
            return torch.zeros(len(keypoints), 0, device=next(self.parameters()).device)
        window = self.settings.window
        diameters = np.full(len(keypoints), window.reference_size, np.float32)
        if sizes is not None:
            diameters = np.where(sizes > 0, sizes, diameters)
        turned = angles if self.patches_turn else None
        backbone = self.patch_extractor or self.extractor
        return patch_features(
            backbone, image, keypoints, diameters, turned, reading, trains(backbone)
        )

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
        embeds chunks of keypoints in thread jobs (inference)."""
        window = parts.window
        if in_jobs:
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
    batch = torch.from_numpy(np.ascontiguousarray(image[None])).to(device)
    fmap = cnn(normalize_image(batch, dtype))
    pts = torch.as_tensor(np.asarray(keypoints), dtype=torch.float32, device=device)
    return l2_normalize(sample_feature_map(fmap, pts[None], cnn.stride)[0])


def build_model(settings: ModelSettings) -> GIFTModel | VCNNModel:
    """A fresh (randomly initialised) model with the given architecture."""
    return GIFTModel(settings) if settings.kind == GROUP_KIND else VCNNModel(settings)
