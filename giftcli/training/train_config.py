"""What defines a training run: :class:`TrainConfig` (the settings every stage shares) with
one part per stage and the changes to the architecture, written next to the weights."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from ..model.keypoint_patches import PATCH_MULTIPLE
from ..model.model_settings import GROUP_KIND, ModelSettings
from ..model.registry import PAPER_DESCRIPTOR, TRAINABLE, architecture
from .samples import SampleConfig
from .triplet_loss import MARGIN


class TrainConfigError(ValueError):
    """A run that cannot be trained as asked (the message says what does not fit)."""


@dataclass(frozen=True)
class ModelChanges:
    """The run's changes to the architecture's group windows and shares; None keeps the
    architecture's."""

    window_mode: str | None = None
    """``detector`` (scale and rotation windows follow the detections) or ``scale`` (the
    scale window only)."""
    window_reference_size: float | None = None
    """Detector windows: the keypoint diameter (px) whose window starts at full resolution."""
    window_scale_step: float | None = None
    """Detector windows: the scale ratio between the embedder's levels (0.5: octaves,
    0.7071: half octaves)."""
    window_depth: int | None = None
    """Detector windows: scale levels of the sampled pyramid."""
    window_blur: str | None = None
    """Detector windows: the anti-aliasing of the pyramid's levels
    (:data:`giftcli.model.group_sampling.BLURS`)."""
    centre_share: float | None = None
    """GIFT models: the share of the descriptor given to the backbone's feature at each
    keypoint's group element (:class:`giftcli.model.networks.BilinearGroupEmbedder`)."""

    def applied(self, model: str, settings: ModelSettings) -> ModelSettings:
        """``settings`` (the architecture of ``model``) with these changes."""
        if self.centre_share is not None:
            if settings.kind != GROUP_KIND:
                raise TrainConfigError(f"{model} has no group embedder to give a centre share")
            settings = replace(settings, centre_share=self.centre_share)
        asked = {
            "mode": self.window_mode,
            "reference_size": self.window_reference_size,
            "depth": self.window_depth,
        }
        changes = {k: v for k, v in asked.items() if v is not None}
        if not changes and self.window_scale_step is None and self.window_blur is None:
            return settings
        if settings.window.mode == "fixed":
            raise TrainConfigError(f"{model} has fixed group windows: no window setting applies")
        grid = settings.grid
        if self.window_scale_step is not None:
            grid = replace(grid, scale_step=self.window_scale_step)
        if self.window_blur is not None:
            grid = replace(grid, blur=self.window_blur)
        return replace(settings, grid=grid, window=replace(settings.window, **changes))


@dataclass(frozen=True)
class ValidationConfig:
    """How a stage is validated: mean PCK@5 over the validation splits, every ``every``
    steps and at a stage's end, keeping the best-scoring weights."""

    every: int = 200
    pairs_per_split: int = 8
    keypoints: int = 512
    """DoG keypoints per validation image."""


@dataclass(frozen=True)
class Stage1Config:
    """Stage 1: the vanilla CNN on GIFT's grid, the group-aligned triplet loss."""

    steps: int = 1000


@dataclass(frozen=True)
class Stage2Config:
    """Stage 2: the group CNNs (with any tuned backbone blocks) on the descriptor loss."""

    steps: int = 1000
    tune_blocks: tuple[str, ...] = ()
    """``gift-xf``: blocks of the pretrained backbone trained beside the group CNNs
    (:data:`giftcli.model.xfeat.DESCRIPTOR_BLOCKS`); none: the backbone stays frozen."""
    backbone_lr_scale: float = 0.1
    """The tuned blocks' learning rate, as a fraction of the group CNNs'."""
    loss_on: str = "descriptor"
    """What the loss and validation see: the whole ``descriptor`` as it is read (keypoint
    patches and centre included) or the group ``embedding`` alone (how the shipped
    ``gift-xf``'s group CNNs were trained); the weights are registered with the
    architecture's reading either way."""
    freeze_embedder: bool = False
    """With ``tune_blocks``: train the tuned blocks alone, the group CNNs kept as the
    run's ``stage2_from`` file has them."""


@dataclass(frozen=True)
class DistillConfig:
    """Distillation (giftcli/training/distillation.py): a patch backbone's blocks, after
    stage 2; ``steps`` 0 keeps the published patch backbone (or the ``stage2_from``
    file's)."""

    steps: int = 0
    lr: float = 1e-4
    """Constant, Adam."""
    blocks: tuple[str, ...] = ()
    """The blocks trained (:data:`giftcli.model.xfeat.DESCRIPTOR_BLOCKS`); none keeps the
    architecture's."""
    teacher_patch: int = 0
    """The targets: 0, the published backbone's feature on the whole image; N, its feature
    on each keypoint's N px patch of the same extent (a student on smaller patches)."""


@dataclass
class TrainConfig:
    """Everything that defines a training run (written next to the weights): the settings
    every stage shares, then the architecture's changes and each stage's own part."""

    model: str = PAPER_DESCRIPTOR
    batch_size: int = 2
    lr_max: float = 1e-3
    """The cosine schedule's start (stage 1, stage 2 and the plain CNN's stage)."""
    lr_min: float = 1e-4
    margin: float = MARGIN
    mining: str = "random"
    precision: str = "fp32"
    seed: int = 0
    pool_max_side: int = 640
    checkpoint_every: int = 25
    sample: SampleConfig = field(default_factory=SampleConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    changes: ModelChanges = field(default_factory=ModelChanges)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    distill: DistillConfig = field(default_factory=DistillConfig)

    @property
    def plain_steps(self) -> int:
        """The plain CNN's one stage: as many steps as GIFT's two stages."""
        return self.stage1.steps + self.stage2.steps

    def model_settings(self) -> ModelSettings:
        """The architecture of ``model`` with this run's changes and tuned blocks.

        Raises:
            TrainConfigError: settings the model cannot have (the message says which).
        """
        try:
            return self._model_settings()
        except TrainConfigError:
            raise
        except ValueError as e:  # ModelSettings' own checks of the changed settings
            raise TrainConfigError(str(e)) from e

    def _model_settings(self) -> ModelSettings:
        settings = self.changes.applied(self.model, architecture(self.model))
        if self.stage2.tune_blocks:
            settings = replace(settings, tuned_blocks=tuple(self.stage2.tune_blocks))
        if self.distill.blocks:
            if settings.patch is None or not settings.patch.blocks:
                raise TrainConfigError(
                    "it has no patch backbone whose blocks distillation could train"
                )
            patch = replace(settings.patch, blocks=tuple(self.distill.blocks))
            settings = replace(settings, patch=patch)
        return settings

    def checked_settings(
        self, stage1_from: Path | None = None, stage2_from: Path | None = None
    ) -> ModelSettings:
        """:meth:`model_settings`, once the run is checked: a model ``gift train`` trains,
        options it has, and the files to start from that it can use.

        Raises:
            TrainConfigError: what does not fit (the message says what).
        """
        if self.model not in TRAINABLE:
            raise TrainConfigError(f"unknown model {self.model!r}; choose from {sorted(TRAINABLE)}")
        settings = self.model_settings()
        no_group_cnns = settings.kind == GROUP_KIND and not settings.embeds
        if no_group_cnns and not self.distill.steps:
            raise TrainConfigError("a centre share of 1 leaves no group CNNs to train")
        if no_group_cnns and stage2_from is not None:
            raise TrainConfigError("it has no group CNNs to take from a file")
        if stage1_from is not None and settings.pretrained_backbone:
            raise TrainConfigError("its backbone is pretrained (XFeat): it has no stage 1 to take")
        if self.stage2.freeze_embedder and not settings.tuned_blocks:
            raise TrainConfigError(
                "a frozen embedder leaves nothing to train: tune a backbone block"
            )
        if self.stage2.freeze_embedder and stage2_from is None:
            raise TrainConfigError("a frozen embedder must come from a trained one (stage2_from)")
        if self.distill.steps and not (settings.patch is not None and settings.patch.blocks):
            raise TrainConfigError("distillation trains a patch backbone, and this model has none")
        teacher = self.distill.teacher_patch
        if teacher and not self.distill.steps:
            raise TrainConfigError("a teacher patch is what distillation learns: give it steps")
        if teacher and (teacher % PATCH_MULTIPLE or teacher <= settings.patch.size):
            raise TrainConfigError(
                f"a teacher patch must be a multiple of {PATCH_MULTIPLE} px larger than the "
                f"model's {settings.patch.size} px, got {teacher}"
            )
        return settings

    def to_dict(self) -> dict:
        """As JSON stores it (the sample's motion modes as ``{name: probability}``)."""
        d = asdict(self)
        d["sample"]["modes"] = {m["name"]: m["probability"] for m in d["sample"]["modes"]}
        return d
