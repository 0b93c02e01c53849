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
that trains it (giftcli/training/distillation.py); one without group CNNs
(``gift-xf-lite``) has that stage alone.

Every run is seeded (sample k of a stage draws from ``rng([seed, stage, k])``), so a
resumed run continues exactly; checkpoints keep model, optimiser, step and the best
validation score, and the best-scoring weights are what gets shipped.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..features.descriptors import model_descriptors
from ..model.descriptor_models import VCNNModel, build_model, cnn_descriptors
from ..model.group_sampling import GIFT_GRID
from ..model.model_settings import GROUP_KIND, PLAIN_KIND
from ..model.precision import DTYPES
from ..model.weights import (
    BACKBONE_PREFIX,
    EMBEDDER_PREFIX,
    PATCH_BACKBONE_PREFIX,
    WeightsError,
    load_xfeat_state,
    register_weights,
    save_torch_atomic,
    sha256_file,
    substate,
)
from ..runtime.atomic import atomic_write_text
from .distillation import MIN_KEYPOINTS, distillation_images, distillation_loss
from .loss_terms import stage1_terms, stage2_terms, vcnn_terms
from .run_folder import RunFolder
from .samples import ImagePool, make_sample
from .schedule import exclusion_radius
from .stages import Stage, StageRunner, TunedBlocks
from .train_config import TrainConfig
from .triplet_loss import triplet_loss

logger = logging.getLogger("giftcli")

STAGE_IDS = {"stage1": 1, "stage2": 2, PLAIN_KIND: 3, "distill": 4}
"""Each stage's seed stream (sample k of a stage draws from ``rng([seed, stage id, k])``)."""


def _load_patch_backbone(model, published: dict[str, torch.Tensor]) -> None:
    """A model's patch backbone (if it has one) starts as the published XFeat."""
    if getattr(model, "patch_extractor", None) is not None:
        model.patch_extractor.net.load_state_dict(published, strict=True)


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
        self.settings = config.checked_settings(stage1_from, stage2_from)  # before the run folder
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
        self.stages = StageRunner(config, self.run, self.validate, progress)

    def _load_val(self, val_dir: Path) -> list:
        from ..data.homography_pairs import load_pairs

        pairs = load_pairs(val_dir)
        per_split: dict[str, list] = {}
        for p in pairs:
            per_split.setdefault(p.split, []).append(p)
        return [
            p for ps in per_split.values() for p in ps[: self.config.validation.pairs_per_split]
        ]

    # ----------------------------------------------------------------- validation
    def validate(self, name: str, describe) -> float | None:
        """Mean PCK@5 over the validation splits (None without a validation set)."""
        if not self.val_pairs:
            return None
        from ..evaluation.pck import evaluate_pck
        from ..features.detectors import DoGDetector

        report = evaluate_pck(
            self.val_pairs,
            DoGDetector(max_keypoints=self.config.validation.keypoints),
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

    # ----------------------------------------------------------------- stages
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
                items.extend(
                    distillation_images(model, self.image_paths, cfg.distill.teacher_patch)
                )
                if not items:
                    raise ValueError(
                        f"no training image has {MIN_KEYPOINTS}+ DoG keypoints to distil on"
                    )
            rng = np.random.default_rng([cfg.seed, STAGE_IDS["distill"], step])
            item = items[int(rng.integers(len(items)))]
            loss, seen = distillation_loss(model, item, step, rng)
            return loss, seen, None

        return step_loss

    def _describer(self, model):
        """What validation reads of a model being trained: its descriptors as shipped."""
        return lambda img, kp: model_descriptors(model, img, kp)

    def _vcnn_stage(self, model: VCNNModel) -> Stage:
        """The baseline's one stage: the whole CNN on the descriptor loss, as many steps
        as GIFT's two stages."""
        cfg = self.config
        return Stage(
            PLAIN_KIND,
            model,
            model.parameters(),
            cfg.plain_steps,
            self._triplet_steps(
                PLAIN_KIND, lambda s, r, m, _: vcnn_terms(model, s, r, m, self.device)
            ),
            self._describer(model),
        )

    def _stage1(self, model, dtype: torch.dtype) -> Stage:
        """Stage 1: the vanilla CNN on GIFT's grid, the group-aligned triplet loss."""
        extractor = model.extractor
        return Stage(
            "stage1",
            extractor,
            extractor.parameters(),
            self.config.stage1.steps,
            self._triplet_steps(
                "stage1",
                lambda s, r, m, _: stage1_terms(extractor, s, GIFT_GRID, r, m, self.device, dtype),
            ),
            torch.no_grad()(
                lambda img, kp: cnn_descriptors(extractor, img, kp.xy, dtype).cpu().numpy()
            ),
        )

    def _stage2(self, model) -> Stage:
        """Stage 2: the group CNNs (and any tuned backbone blocks) on the descriptor loss."""
        cfg = self.config
        trained, params = model.embedder, [{"params": list(model.embedder.parameters())}]
        if self.settings.tuned_blocks:
            trained = TunedBlocks(model.extractor.net, self.settings.tuned_blocks, model.embedder)
            blocks = {
                "params": list(trained.blocks.parameters()),
                "lr_scale": cfg.stage2.backbone_lr_scale,
            }
            params = [blocks] if cfg.stage2.freeze_embedder else [*params, blocks]
            model.embedder.requires_grad_(not cfg.stage2.freeze_embedder)
            trained.blocks.requires_grad_(True)
            logger.info(
                "stage 2 also tunes XFeat's %s at %g x the learning rate",
                ", ".join(self.settings.tuned_blocks),
                cfg.stage2.backbone_lr_scale,
            )
        return Stage(
            "stage2",
            trained,
            params,
            cfg.stage2.steps,
            self._triplet_steps(
                "stage2",
                lambda s, r, m, side: stage2_terms(model, s, r, m, side, cfg.sample, self.device),
            ),
            self._describer(model),
        )

    def _distillation_stage(self, model) -> Stage:
        """Distillation: the patch backbone's blocks (from the ``stage2_from`` file's where
        it has them), the rest of the model frozen."""
        cfg = self.config
        net, blocks = model.patch_extractor.net, model.settings.patch.blocks
        if self.stage2_from is not None:
            state = torch.load(self.stage2_from, map_location="cpu", weights_only=True)
            taken = substate(state, f"{PATCH_BACKBONE_PREFIX}net.")
            if taken:
                net.load_state_dict(taken, strict=False)
                logger.info("distillation starts from the patch backbone of %s", self.stage2_from)
        model.eval()
        model.requires_grad_(False)
        trained = TunedBlocks(net, blocks)
        trained.blocks.requires_grad_(True)
        logger.info("distillation: the patch backbone's %s", ", ".join(blocks))
        return Stage(
            "distill",
            trained,
            trained.parameters(),
            cfg.distill.steps,
            self._distillation_steps(model),
            self._describer(model),
            lr_at=lambda step, total: cfg.distill.lr,
        )

    def _backbone(self, model, published, dtype: torch.dtype, resume: bool) -> float | None:
        """A group model's backbone before stage 2: XFeat's published network, the
        ``stage1_from`` file's CNN, or stage 1 (its score returned); then frozen."""
        if published is not None:
            state, digest = published
            model.extractor.net.load_state_dict(state, strict=True)
            _load_patch_backbone(model, state)
            logger.info("stage 1: none, the pretrained XFeat backbone (sha256 %s)", digest)
            score = None
        elif self.stage1_from is not None:
            state = torch.load(self.stage1_from, map_location="cpu", weights_only=True)
            model.extractor.load_state_dict(state["model"])
            logger.info("stage 1: extractor taken from %s", self.stage1_from)
            score = None
        else:
            score = self.stages.run_stage(self._stage1(model, dtype), resume)
            save_torch_atomic(
                self.run_dir / "stage1-extractor.pt", {"model": model.extractor.state_dict()}
            )
        model.extractor.requires_grad_(False)
        return score

    def _start_stage2_from(self, model) -> None:
        """Take the group CNNs (and any tuned blocks' weights) of a weights file that
        ``gift train`` wrote for this architecture; the other tuned blocks stay XFeat's."""
        path = self.stage2_from
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any failure here means the file is unusable
            raise WeightsError(f"{path}: cannot load weights: {e}") from e
        try:
            model.embedder.load_state_dict(substate(state, EMBEDDER_PREFIX), strict=True)
        except RuntimeError as e:
            raise WeightsError(f"{path}: not group CNNs of {self.config.model}: {e}") from e
        tuned = substate(state, f"{BACKBONE_PREFIX}net.")
        untrained = sorted({k.split(".")[0] for k in tuned} - set(self.settings.tuned_blocks))
        if untrained:
            raise WeightsError(f"{path}: its tuned blocks {untrained} are not tuned in this run")
        model.extractor.net.load_state_dict(tuned, strict=False)
        logger.info("stage 2 starts from %s", path)

    # ----------------------------------------------------------------- run
    def train(self, output: Path, resume: bool = False) -> dict:
        """Train every stage, register the best weights at ``output``; returns provenance."""
        cfg = self.config
        torch.manual_seed(cfg.seed)
        trained_settings = self.settings
        if cfg.stage2.loss_on == "embedding" and self.settings.kind == GROUP_KIND:
            trained_settings = replace(self.settings, centre_share=0.0, patch=None, image_share=0.0)
        dtype = DTYPES[cfg.precision]
        model = build_model(trained_settings).to(self.device).set_precision(dtype)
        published = load_xfeat_state() if self.settings.pretrained_backbone else None
        config_text = json.dumps(cfg.to_dict(), indent=2)
        data_text = "\n".join(str(p) for p in self.image_paths) + "\n"
        self.run.start(config_text, data_text, resume)
        t0 = time.time()
        scores: dict[str, float | None] = {}
        if isinstance(model, VCNNModel):
            scores[PLAIN_KIND] = self.stages.run_stage(self._vcnn_stage(model), resume)
        else:
            stage1 = self._backbone(model, published, dtype, resume)
            if published is None and self.stage1_from is None:  # stage 1 ran
                scores["stage1"] = stage1
            if self.stage2_from is not None:
                self._start_stage2_from(model)
            if self.settings.embeds:  # a model without group CNNs is only distilled
                scores["stage2"] = self.stages.run_stage(self._stage2(model), resume)
        if trained_settings is not self.settings:
            model = self._read_as_architecture(model, published).set_precision(dtype)
        if cfg.distill.steps:
            stage = self._distillation_stage(model)
            scores["distill"] = self.stages.run_stage(stage, resume)
        model.eval()
        return self._register(model, output, scores, time.time() - t0)

    def _read_as_architecture(self, model, published):
        """The weights trained on the embedding alone, in a model read as the architecture
        is (centre, patches and image share back)."""
        read = build_model(self.settings)
        if published is not None:
            _load_patch_backbone(read, published[0])
        left = read.load_state_dict(model.state_dict(), strict=False)
        if left.unexpected_keys or any(
            not k.startswith(PATCH_BACKBONE_PREFIX) for k in left.missing_keys
        ):
            raise RuntimeError(f"the trained weights do not fit {self.config.model}: {left}")
        return read.to(self.device)

    def _register(self, model, output: Path, scores: dict, seconds: float) -> dict:
        """Register the weights at ``output`` with their provenance (also written beside
        them as ``.train.json``); returns the provenance."""
        cfg = self.config
        provenance = {
            "config": cfg.to_dict(),
            "num_images": len(self.image_paths),
            "train_seconds_this_run": round(seconds, 1),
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
