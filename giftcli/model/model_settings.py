"""The architecture of a learned descriptor (:class:`ModelSettings`), as its manifest
entry records it."""

from __future__ import annotations

from dataclasses import dataclass

from .group_sampling import GroupGrid
from .group_windows import GroupWindow
from .keypoint_patches import PatchReading
from .xfeat import DESCRIPTOR_BLOCKS, XFEAT

GROUP_KIND, PLAIN_KIND = "gift", "vcnn"
"""The two kinds of model (:attr:`ModelSettings.kind`), as manifests record them."""

BACKBONES = ("cnn", XFEAT)
"""The networks a GIFT model can run on its warps (:attr:`ModelSettings.backbone`)."""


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
    (:class:`giftcli.model.networks.BilinearGroupEmbedder`; 0: the embedding alone; 1:
    that feature alone, no group CNNs, so that the window needs one scale).
    ``patch`` puts the backbone's feature on a patch cut to each keypoint's frame in
    front of all that, with the cosine share it names (giftcli/model/keypoint_patches.py;
    read by the backbone, or by a copy of it whose ``patch.blocks`` were trained for
    patches). ``image_share`` puts, after the patch, the pretrained backbone's own
    feature on the whole upright image at its native resolution (what the ``xfeat``
    descriptor is) at that share; the group embedding has what the two leave.
    ``centre_references``, for a model without group CNNs (``centre_share`` 1): the
    reference sizes (:attr:`GroupWindow.reference_size`) at which the centre is read,
    each an equal share of the group part (none: the window's alone), so that one set of
    warps gives a keypoint's feature at several levels.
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
    centre_references: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose from {list(BACKBONES)}")
        if not 0.0 <= self.centre_share <= 1.0:
            raise ValueError(f"centre_share must be in [0, 1], got {self.centre_share}")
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
        if self.centre_references and (self.embeds or min(self.centre_references) <= 0):
            raise ValueError("centre references are > 0 px, for a model without group CNNs")
        if (self.patch.share if self.patch else 0.0) + self.image_share >= 1.0:
            raise ValueError("the patch and image shares leave nothing to the group embedding")

    @property
    def embeds(self) -> bool:
        """Whether the model has group CNNs (a ``centre_share`` below 1)."""
        return self.centre_share < 1.0

    @property
    def centre_sizes(self) -> tuple[float, ...]:
        """The reference sizes the group centre is read at: ``centre_references``, else
        the window's own."""
        return self.centre_references or (self.window.reference_size,)

    @property
    def own_weights(self) -> bool:
        """Whether anything of the model is trained here (else it is a pretrained
        backbone read as the settings say, with no weights file of its own)."""
        patch_blocks = self.patch.blocks if self.patch else ()
        return not self.pretrained_backbone or self.embeds or bool(self.tuned_blocks + patch_blocks)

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
        if self.centre_references:
            d["centre_references"] = list(self.centre_references)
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
            centre_references=tuple(float(r) for r in d.get("centre_references", ())),
        )
