"""The training loop: stage 1 (vanilla CNN, group-aligned loss), stage 2 (group CNNs).

``gift``/``gift-r``/``gift-dw``: stage 1 trains the extractor on GIFT's 5x5 grid with a triplet
loss on the raw group features, each element aligned by the pair's local scale and
rotation offsets; stage 2 freezes it and trains the bilinear group embedder with a
triplet loss on the 128-d descriptors. ``gift-r`` reuses the stage-1 extractor of
``gift`` (``stage1_from``), as the authors share it. ``vcnn`` trains the baseline
CNN with the descriptor loss for the same total number of steps. ``gift-xf`` has no
stage 1: its backbone is XFeat's pretrained network, frozen, and stage 2 trains its
group CNNs (with ``tune_blocks``, beside some of its blocks at a lower learning rate).
A model with a patch backbone of its own (``gift-xf-s``) then has a distillation stage
that trains it (giftcli/training/distillation.py).

Every run is seeded (sample k of a stage draws from ``rng([seed, stage, k])``), so a
resumed run continues exactly; checkpoints keep model, optimiser, step and the best
validation score, and the best-scoring weights are what gets shipped.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..model.descriptor_models import (
    GROUP_KIND,
    PLAIN_KIND,
    ModelSettings,
    VCNNModel,
    build_model,
    describe_with_cnn,
)
from ..model.group_sampling import GIFT_GRID
from ..model.precision import DTYPES
from ..model.registry import PAPER_DESCRIPTOR, TRAINABLE, architecture
from ..model.weights import (
    BACKBONE_PREFIX,
    PATCH_BACKBONE_PREFIX,
    WeightsError,
    load_xfeat_state,
    register_weights,
    save_torch_atomic,
    sha256_file,
)
from ..runtime.atomic import atomic_write_text
from ..runtime.progress import progress_bar
from .distillation import MIN_KEYPOINTS, distillation_images, distillation_loss
from .loss_terms import stage1_terms, stage2_terms, vcnn_terms
from .run_folder import RunFolder
from .samples import ImagePool, SampleConfig, make_sample
from .schedule import exclusion_radius, learning_rate
from .triplet_loss import (
    MARGIN,
    triplet_loss,
)

logger = logging.getLogger("giftcli")

STAGE_IDS = {"stage1": 1, "stage2": 2, PLAIN_KIND: 3, "distill": 4}


def _load_patch_backbone(model, published: dict[str, torch.Tensor]) -> None:
    """A model's patch backbone (if it has one) starts as the published XFeat."""
    if getattr(model, "patch_extractor", None) is not None:
        model.patch_extractor.net.load_state_dict(published, strict=True)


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
                raise ValueError(f"{self.model} has no group embedder: --centre-share is for gift")
            settings = replace(settings, centre_share=self.centre_share)
        if self.tune_blocks:
            settings = replace(settings, tuned_blocks=tuple(self.tune_blocks))
        if self.distill_blocks:
            if settings.patch is None or not settings.patch.blocks:
                raise ValueError("it has no patch backbone: --distill-block is for gift-xf-s")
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
            raise ValueError(
                f"{self.model} has fixed group windows: the window settings are for gift-dw"
            )
        grid = settings.grid
        if self.window_scale_step is not None:
            grid = replace(grid, scale_step=self.window_scale_step)
        if self.window_blur is not None:
            grid = replace(grid, blur=self.window_blur)
        return replace(settings, grid=grid, window=replace(settings.window, **changes))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sample"]["modes"] = {m["name"]: m["probability"] for m in d["sample"]["modes"]}
        return d


class _TunedStage(torch.nn.Module):
    """What a stage trains when it tunes backbone blocks: those blocks, and in stage 2 the
    embedder (checkpointed together). The blocks stay in eval mode: their BatchNorm keeps
    XFeat's running statistics."""

    def __init__(
        self,
        net: torch.nn.Module,
        blocks: tuple[str, ...],
        embedder: torch.nn.Module | None = None,
    ) -> None:
        super().__init__()
        if embedder is not None:
            self.embedder = embedder
        self.blocks = torch.nn.ModuleDict({b: getattr(net, b) for b in blocks})

    def train(self, mode: bool = True) -> _TunedStage:
        super().train(mode)
        self.blocks.eval()
        return self


class _StageDescriptor:
    """A model being trained, seen through the descriptor interface for validation."""

    def __init__(self, name: str, describe) -> None:
        self.name = name
        self._describe = describe

    def describe(self, image: np.ndarray, keypoints) -> np.ndarray:
        return self._describe(image, keypoints)


class Trainer:
    """Runs one model's training (all its stages) in ``run_dir``, resumable."""

    def __init__(
        self,
        config: TrainConfig,
        image_paths: list[Path],
        run_dir: Path,
        device: torch.device,
        val_dir: Path | None = None,
        stage1_from: Path | None = None,
        stage2_from: Path | None = None,
        progress: bool = True,
    ) -> None:
        if config.model not in TRAINABLE:
            raise ValueError(f"unknown model {config.model!r}; choose from {sorted(TRAINABLE)}")
        self.settings = config.model_settings()  # before the run folder: bad window settings
        if stage1_from is not None and self.settings.pretrained_backbone:
            raise ValueError("its backbone is pretrained (XFeat): it has no stage 1 to take")
        if config.freeze_embedder and not self.settings.tuned_blocks:
            raise ValueError("a frozen embedder leaves nothing to train: tune a backbone block")
        if config.freeze_embedder and stage2_from is None:
            raise ValueError("a frozen embedder must come from a trained one (stage2_from)")
        patch = self.settings.patch
        if config.distill_steps and not (patch is not None and patch.blocks):
            raise ValueError("distillation trains a patch backbone, and this model has none")
        self.config = config
        self.image_paths = [Path(p) for p in image_paths]
        self.run_dir = Path(run_dir)
        self.device = device
        self.stage1_from = stage1_from
        self.stage2_from = stage2_from
        self.progress = progress
        self.run = RunFolder(self.run_dir)
        self.val_pairs = self._load_val(val_dir) if val_dir else []
        self.pool: ImagePool | None = None

    def _load_val(self, val_dir: Path) -> list:
        from ..data.homography_pairs import load_pairs

        pairs = load_pairs(val_dir)
        per_split: dict[str, list] = {}
        for p in pairs:
            per_split.setdefault(p.split, []).append(p)
        return [p for ps in per_split.values() for p in ps[: self.config.val_pairs_per_split]]

    # ----------------------------------------------------------------- validation
    def validate(self, name: str, describe) -> float | None:
        """Mean PCK@5 over the validation splits (None without a validation set)."""
        if not self.val_pairs:
            return None
        from ..evaluation.pck import evaluate_pck
        from ..features.detectors import DoGDetector

        report = evaluate_pck(
            self.val_pairs,
            DoGDetector(max_keypoints=self.config.val_keypoints),
            [_StageDescriptor(name, describe)],
        )
        summary = report.summary()[name]
        # a split whose pairs all went unscored has None: it is left out, not counted as 0
        splits = {
            k: v["pck@5"] for k, v in summary.items() if k != "all" and v["pck@5"] is not None
        }
        logger.info(
            "%s validation PCK@5: %s",
            name,
            ", ".join(f"{k} {100 * v:.1f}" for k, v in sorted(splits.items())),
        )
        return float(np.mean(list(splits.values()))) if splits else None

    # ----------------------------------------------------------------- loop
    def _triplet_steps(self, stage: str, terms_fn):
        """A triplet stage's ``step_loss``: a batch of synthetic pairs, ``terms_fn``'s
        terms of each, the triplet loss over all of them."""
        cfg = self.config
        stage_id = STAGE_IDS[stage]

        def step_loss(step: int, steps: int) -> tuple[torch.Tensor, int, float]:
            if self.pool is None:
                self.pool = ImagePool(self.image_paths, cfg.pool_max_side)
            radius = exclusion_radius(step, steps)
            pos, neg, act = [], [], []
            for b in range(cfg.batch_size):
                rng = np.random.default_rng([cfg.seed, stage_id, step, b])
                sample = None
                while sample is None:
                    index = int(rng.integers(len(self.pool)))
                    sample = make_sample(self.pool, index, cfg.sample, rng, GIFT_GRID)
                mining_rng = torch.Generator().manual_seed(int(rng.integers(2**62)))
                side_rng = np.random.default_rng([cfg.seed, stage_id, step, b, 1])
                mining = (cfg.margin, cfg.mining, mining_rng)
                p, n, a = terms_fn(sample, radius, mining, side_rng)
                pos.append(p)
                neg.append(n)
                act.append(a)
            loss, nonzero = triplet_loss(torch.cat(pos), torch.cat(neg), torch.cat(act), cfg.margin)
            return loss, nonzero, radius

        return step_loss

    def _distillation_steps(self, model):
        """The distillation stage's ``step_loss`` (giftcli/training/distillation.py); its
        images are prepared on the first step."""
        cfg = self.config
        items: list = []

        def step_loss(step: int, steps: int) -> tuple[torch.Tensor, int, None]:
            if not items:
                items.extend(distillation_images(model, self.image_paths))
                if not items:
                    raise ValueError(
                        f"no training image has {MIN_KEYPOINTS}+ DoG keypoints to distil on"
                    )
            rng = np.random.default_rng([cfg.seed, STAGE_IDS["distill"], step])
            item = items[int(rng.integers(len(items)))]
            loss, seen = distillation_loss(model, item, step, rng)
            return loss, seen, None

        return step_loss

    def _run_stage(
        self,
        stage: str,
        module: torch.nn.Module,
        params,
        steps: int,
        step_loss,
        val_fn,
        resume: bool,
        lr_at=None,
    ) -> float | None:
        """Train ``module`` for ``steps``: ``step_loss(step, steps)`` gives the loss, the
        count of active terms and the exclusion radius (None where there is none);
        ``lr_at(step, steps)`` the learning rate (default: the reference schedule)."""
        cfg = self.config
        lr_at = lr_at or (lambda step, total: learning_rate(step, total, cfg.lr_max, cfg.lr_min))
        optim = torch.optim.Adam(params, lr=cfg.lr_max)
        start, best = 0, None
        ckpt = self.run.checkpoint(stage)
        if resume and ckpt.exists():
            state = torch.load(ckpt, map_location="cpu", weights_only=True)
            module.load_state_dict(state["model"])
            optim.load_state_dict(state["optim"])
            start, best = int(state["step"]), state["best"]
            best = None if best is None or np.isnan(best) else float(best)
            self.run.truncate_log(stage, start)
            logger.info("%s: resuming at step %d", stage, start)
        if start >= steps:
            return best
        t_last = time.time()
        with progress_bar(range(start, steps), stage, self.progress) as bar:
            for step in bar:
                lr = lr_at(step, steps)
                for group in optim.param_groups:
                    group["lr"] = lr * group.get("lr_scale", 1.0)
                module.train()
                loss, nonzero, radius = step_loss(step, steps)
                optim.zero_grad(set_to_none=True)
                loss.backward()
                optim.step()
                done = step + 1
                val = None
                if val_fn is not None and (done % cfg.val_every == 0 or done == steps):
                    module.eval()
                    val = self.validate(stage, val_fn)
                    if val is not None and (best is None or val > best):
                        best = val
                        save_torch_atomic(
                            self.run.best(stage),
                            {"model": module.state_dict(), "step": done, "val": val},
                        )
                    logger.info(
                        "%s step %d: validation mean PCK@5 %.4f (best %.4f)",
                        stage,
                        done,
                        val if val is not None else float("nan"),
                        best if best is not None else float("nan"),
                    )
                now = time.time()
                self.run.log(
                    {
                        "stage": stage,
                        "step": done,
                        "loss": f"{loss.item():.5f}",
                        "active": nonzero,
                        "lr": f"{lr:.6g}",
                        "radius": "" if radius is None else f"{radius:.3f}",
                        "seconds": f"{now - t_last:.3f}",
                        "val_pck5": "" if val is None else f"{val:.5f}",
                    }
                )
                t_last = now
                if done % cfg.checkpoint_every == 0 or done == steps:
                    save_torch_atomic(
                        ckpt,
                        {
                            "model": module.state_dict(),
                            "optim": optim.state_dict(),
                            "step": done,
                            "best": float("nan") if best is None else best,
                        },
                    )
        return best

    def _finish_stage(self, stage: str, module: torch.nn.Module) -> None:
        """Load the best validated weights of a stage (the last ones without validation)."""
        best = self.run.best(stage)
        if best.exists():
            module.load_state_dict(torch.load(best, map_location="cpu", weights_only=True)["model"])

    def _start_stage2_from(self, model) -> None:
        """Take the group CNNs (and any tuned blocks' weights) of a weights file that
        ``gift train`` wrote for this architecture; the other tuned blocks stay XFeat's."""
        path = self.stage2_from
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any failure here means the file is unusable
            raise WeightsError(f"{path}: cannot load weights: {e}") from e
        embedder = {
            k.removeprefix("embedder."): v for k, v in state.items() if k.startswith("embedder.")
        }
        try:
            model.embedder.load_state_dict(embedder, strict=True)
        except RuntimeError as e:
            raise WeightsError(f"{path}: not group CNNs of {self.config.model}: {e}") from e
        net = f"{BACKBONE_PREFIX}net."
        tuned = {k.removeprefix(net): v for k, v in state.items() if k.startswith(net)}
        untrained = sorted({k.split(".")[0] for k in tuned} - set(self.settings.tuned_blocks))
        if untrained:
            raise WeightsError(f"{path}: its tuned blocks {untrained} are not tuned in this run")
        model.extractor.net.load_state_dict(tuned, strict=False)
        logger.info("stage 2 starts from %s", path)

    def _distil(self, model, dtype: torch.dtype, resume: bool) -> float | None:
        """The distillation stage: the patch backbone's blocks (from the ``stage2_from``
        file's where it has them), the rest of the model frozen."""
        cfg = self.config
        net, blocks = model.patch_extractor.net, model.settings.patch.blocks
        if self.stage2_from is not None:
            state = torch.load(self.stage2_from, map_location="cpu", weights_only=True)
            prefix = f"{PATCH_BACKBONE_PREFIX}net."
            taken = {k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)}
            if taken:
                net.load_state_dict(taken, strict=False)
                logger.info("distillation starts from the patch backbone of %s", self.stage2_from)
        model.eval()
        model.requires_grad_(False)
        trained = _TunedStage(net, blocks)
        trained.blocks.requires_grad_(True)
        logger.info("distillation: the patch backbone's %s", ", ".join(blocks))
        best = self._run_stage(
            "distill",
            trained,
            trained.parameters(),
            cfg.distill_steps,
            self._distillation_steps(model),
            lambda img, kp: model.describe(img, kp.xy, kp.sizes, kp.angles, dtype=dtype),
            resume,
            lr_at=lambda step, total: cfg.distill_lr,
        )
        self._finish_stage("distill", trained)
        return best

    def train(self, output: Path, resume: bool = False) -> dict:
        """Train every stage, register the best weights at ``output``; returns provenance."""
        cfg = self.config
        torch.manual_seed(cfg.seed)
        trained_settings = self.settings
        if cfg.loss_on == "embedding" and self.settings.kind == GROUP_KIND:
            trained_settings = replace(self.settings, centre_share=0.0, patch=None, image_share=0.0)
        model = build_model(trained_settings).to(self.device)
        published = load_xfeat_state() if self.settings.pretrained_backbone else None
        dtype = DTYPES[cfg.precision]
        config_text = json.dumps(cfg.to_dict(), indent=2)
        data_text = "\n".join(str(p) for p in self.image_paths) + "\n"
        self.run.start(config_text, data_text, resume)
        t0 = time.time()
        scores: dict[str, float | None] = {}
        if isinstance(model, VCNNModel):
            steps = cfg.stage1_steps + cfg.stage2_steps
            scores[PLAIN_KIND] = self._run_stage(
                PLAIN_KIND,
                model,
                model.parameters(),
                steps,
                self._triplet_steps(
                    PLAIN_KIND, lambda s, r, m, _: vcnn_terms(model, s, r, m, self.device, dtype)
                ),
                lambda img, kp: describe_with_cnn(model.extractor, img, kp.xy, dtype),
                resume,
            )
            self._finish_stage(PLAIN_KIND, model)
        else:
            if published is not None:
                state, digest = published
                model.extractor.net.load_state_dict(state, strict=True)
                _load_patch_backbone(model, state)
                logger.info("stage 1: none, the pretrained XFeat backbone (sha256 %s)", digest)
            elif self.stage1_from is not None:
                state = torch.load(self.stage1_from, map_location="cpu", weights_only=True)
                model.extractor.load_state_dict(state["model"])
                logger.info("stage 1: extractor taken from %s", self.stage1_from)
            else:
                scores["stage1"] = self._run_stage(
                    "stage1",
                    model.extractor,
                    model.extractor.parameters(),
                    cfg.stage1_steps,
                    self._triplet_steps(
                        "stage1",
                        lambda s, r, m, _: stage1_terms(
                            model.extractor, s, GIFT_GRID, r, m, self.device, dtype
                        ),
                    ),
                    lambda img, kp: describe_with_cnn(model.extractor, img, kp.xy, dtype),
                    resume,
                )
                self._finish_stage("stage1", model.extractor)
                save_torch_atomic(
                    self.run_dir / "stage1-extractor.pt", {"model": model.extractor.state_dict()}
                )
            model.extractor.requires_grad_(False)
            if self.stage2_from is not None:
                self._start_stage2_from(model)
            trained, params = model.embedder, [{"params": list(model.embedder.parameters())}]
            if self.settings.tuned_blocks:
                trained = _TunedStage(
                    model.extractor.net, self.settings.tuned_blocks, model.embedder
                )
                blocks = {
                    "params": list(trained.blocks.parameters()),
                    "lr_scale": cfg.backbone_lr_scale,
                }
                params = [blocks] if cfg.freeze_embedder else [*params, blocks]
                model.embedder.requires_grad_(not cfg.freeze_embedder)
                trained.blocks.requires_grad_(True)
                logger.info(
                    "stage 2 also tunes XFeat's %s at %g x the learning rate",
                    ", ".join(self.settings.tuned_blocks),
                    cfg.backbone_lr_scale,
                )
            scores["stage2"] = self._run_stage(
                "stage2",
                trained,
                params,
                cfg.stage2_steps,
                self._triplet_steps(
                    "stage2",
                    lambda s, r, m, side: stage2_terms(
                        model, s, r, m, side, cfg.sample, self.device, dtype
                    ),
                ),
                lambda img, kp: model.describe(img, kp.xy, kp.sizes, kp.angles, dtype=dtype),
                resume,
            )
            self._finish_stage("stage2", trained)
        if trained_settings is not self.settings:  # the same weights, read as the architecture is
            read = build_model(self.settings)
            if published is not None:
                _load_patch_backbone(read, published[0])
            left = read.load_state_dict(model.state_dict(), strict=False)
            if left.unexpected_keys or any(
                not k.startswith(PATCH_BACKBONE_PREFIX) for k in left.missing_keys
            ):
                raise RuntimeError(f"the trained weights do not fit {cfg.model}: {left}")
            model = read.to(self.device)
        if cfg.distill_steps:
            scores["distill"] = self._distil(model, dtype, resume)
        model.eval()
        provenance = {
            "config": cfg.to_dict(),
            "num_images": len(self.image_paths),
            "train_seconds_this_run": round(time.time() - t0, 1),
            "validation_mean_pck5": scores,
            "stage1_from": str(self.stage1_from) if self.stage1_from else None,
            "stage1_sha256": sha256_file(self.stage1_from) if self.stage1_from else None,
            "stage2_from": str(self.stage2_from) if self.stage2_from else None,
            "stage2_sha256": sha256_file(self.stage2_from) if self.stage2_from else None,
            "device": str(self.device),
        }
        digest = register_weights(cfg.model, model.cpu(), output, provenance)
        provenance["sha256"] = digest
        atomic_write_text(
            Path(output).with_suffix(".train.json"),
            json.dumps({**provenance, "data_list": [str(p) for p in self.image_paths]}, indent=2),
        )
        return provenance
