"""What defines a training run: :class:`TrainConfig`, written next to the weights."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from ..model.model_settings import GROUP_KIND, ModelSettings
from ..model.registry import PAPER_DESCRIPTOR, TRAINABLE, architecture
from .samples import SampleConfig
from .triplet_loss import MARGIN


@dataclass
class TrainConfig:
    """Everything that defines a training run (written next to the weights)."""

    model: str = PAPER_DESCRIPTOR
    stage1_steps: int = 1000
    stage2_steps: int = 1000
    batch_size: int = 2
    lr_max: float = 1e-3
    lr_min: float = 1e-4
    margin: float = MARGIN
    mining: str = "random"
    precision: str = "fp32"
    seed: int = 0
    pool_max_side: int = 640
    val_every: int = 200
    val_pairs_per_split: int = 8
    val_keypoints: int = 512
    checkpoint_every: int = 25
    window_mode: str | None = None
    """``gift-dw``: ``detector`` (scale and rotation windows follow the detections) or
    ``scale`` (the scale window only); None keeps the architecture's."""
    window_reference_size: float | None = None
    """Detector windows: the keypoint diameter (px) whose window starts at full
    resolution; None keeps the architecture's."""
    window_scale_step: float | None = None
    """Detector windows: the scale ratio between the embedder's levels (0.5: octaves,
    0.7071: half octaves); None keeps the architecture's."""
    window_depth: int | None = None
    """Detector windows: scale levels of the sampled pyramid; None keeps the architecture's."""
    window_blur: str | None = None
    """Detector windows: the anti-aliasing of the pyramid's levels
    (:data:`giftcli.model.group_sampling.BLURS`); None keeps the architecture's."""
    centre_share: float | None = None
    """GIFT models: the share of the descriptor given to the backbone's feature at each
    keypoint's group element (:class:`giftcli.model.networks.BilinearGroupEmbedder`);
    None keeps the architecture's."""
    tune_blocks: tuple[str, ...] = ()
    """``gift-xf``: blocks of the pretrained backbone trained in stage 2 beside the group
    CNNs (:data:`giftcli.model.xfeat.DESCRIPTOR_BLOCKS`); none: the backbone stays frozen."""
    backbone_lr_scale: float = 0.1
    """The tuned blocks' learning rate, as a fraction of the group CNNs'."""
    loss_on: str = "descriptor"
    """GIFT models: what stage 2's loss and validation see, the whole ``descriptor`` as it
    is read (keypoint patches and centre included) or the group ``embedding`` alone (how
    the shipped ``gift-xf``'s group CNNs were trained); the weights are registered with
    the architecture's reading either way."""
    freeze_embedder: bool = False
    """``gift-xf`` with ``tune_blocks``: stage 2 trains the tuned blocks alone, the group
    CNNs kept as the run's ``stage2_from`` file has them."""
    distill_steps: int = 0
    """Models with a patch backbone (``patch.blocks``): steps of the distillation stage
    after stage 2 (giftcli/training/distillation.py); 0: the patch backbone stays the
    published one (or the ``stage2_from`` file's)."""
    distill_lr: float = 1e-4
    """The distillation stage's learning rate (constant, Adam)."""
    distill_blocks: tuple[str, ...] = ()
    """Models with a patch backbone: the blocks of it that distillation trains
    (:data:`giftcli.model.xfeat.DESCRIPTOR_BLOCKS`); none keeps the architecture's."""
    sample: SampleConfig = field(default_factory=SampleConfig)

    def model_settings(self) -> ModelSettings:
        """The architecture of ``model`` with this run's window settings."""
        settings = architecture(self.model)
        if self.centre_share is not None:
            if settings.kind != GROUP_KIND:
                raise ValueError(f"{self.model} has no group embedder to give a centre share")
            settings = replace(settings, centre_share=self.centre_share)
        if self.tune_blocks:
            settings = replace(settings, tuned_blocks=tuple(self.tune_blocks))
        if self.distill_blocks:
            if settings.patch is None or not settings.patch.blocks:
                raise ValueError("it has no patch backbone whose blocks distillation could train")
            patch = replace(settings.patch, blocks=tuple(self.distill_blocks))
            settings = replace(settings, patch=patch)
        asked = {
            "mode": self.window_mode,
            "reference_size": self.window_reference_size,
            "depth": self.window_depth,
        }
        changes = {k: v for k, v in asked.items() if v is not None}
        if not changes and self.window_scale_step is None and self.window_blur is None:
            return settings
        if settings.window.mode == "fixed":
            raise ValueError(f"{self.model} has fixed group windows: no window setting applies")
        grid = settings.grid
        if self.window_scale_step is not None:
            grid = replace(grid, scale_step=self.window_scale_step)
        if self.window_blur is not None:
            grid = replace(grid, blur=self.window_blur)
        return replace(settings, grid=grid, window=replace(settings.window, **changes))

    def checked_settings(
        self, stage1_from: Path | None = None, stage2_from: Path | None = None
    ) -> ModelSettings:
        """:meth:`model_settings`, once the run is checked: a model ``gift train`` trains,
        options it has, and the files to start from that it can use.

        Raises:
            ValueError: what does not fit (the message says what).
        """
        if self.model not in TRAINABLE:
            raise ValueError(f"unknown model {self.model!r}; choose from {sorted(TRAINABLE)}")
        settings = self.model_settings()
        if settings.kind == GROUP_KIND and not settings.embeds:
            raise ValueError("a centre share of 1 leaves no group CNNs to train")
        if stage1_from is not None and settings.pretrained_backbone:
            raise ValueError("its backbone is pretrained (XFeat): it has no stage 1 to take")
        if self.freeze_embedder and not settings.tuned_blocks:
            raise ValueError("a frozen embedder leaves nothing to train: tune a backbone block")
        if self.freeze_embedder and stage2_from is None:
            raise ValueError("a frozen embedder must come from a trained one (stage2_from)")
        if self.distill_steps and not (settings.patch is not None and settings.patch.blocks):
            raise ValueError("distillation trains a patch backbone, and this model has none")
        return settings

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sample"]["modes"] = {m["name"]: m["probability"] for m in d["sample"]["modes"]}
        return d
