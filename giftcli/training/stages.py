"""One training stage as an object (what it trains, with which parameters, on which loss,
for how many steps, validated how) and the loop that runs any stage: resumable from its
checkpoint, logging every step, keeping its best validated weights.

The stages of a model (:class:`giftcli.training.trainer.Trainer` builds them): stage 1
(the vanilla CNN on the group-aligned loss), stage 2 (the group CNNs, with any tuned
backbone blocks), the plain-CNN baseline's one stage, and distillation (a patch
backbone's blocks).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..model.weights import save_torch_atomic
from ..runtime.progress import progress_bar
from .run_folder import RunFolder
from .schedule import learning_rate
from .train_config import TrainConfig

logger = logging.getLogger("giftcli")

StepLoss = Callable[[int, int], tuple[torch.Tensor, int, float | None]]
"""``step_loss(step, steps)``: the loss, the count of active terms and the exclusion
radius (None where there is none)."""


@dataclass
class Stage:
    """One stage of a training run.

    ``module`` is what is trained and checkpointed; ``params`` Adam's parameters or
    parameter groups (a group's ``lr_scale`` scales the learning rate); ``describe``
    ``(image, keypoints) -> descriptors`` for validation (None: not validated);
    ``lr_at(step, steps)`` the learning rate (None: the reference schedule).
    """

    name: str
    module: torch.nn.Module
    params: object
    steps: int
    step_loss: StepLoss
    describe: Callable | None
    lr_at: Callable[[int, int], float] | None = None


class TunedBlocks(torch.nn.Module):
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

    def train(self, mode: bool = True) -> TunedBlocks:
        super().train(mode)
        self.blocks.eval()
        return self


@dataclass
class StageRunner:
    """Runs stages in one run folder with one config; ``validate(name, describe)`` gives
    a stage's validation score (None without a validation set)."""

    config: TrainConfig
    run: RunFolder
    validate: Callable[[str, Callable], float | None]
    progress: bool = True

    def run_stage(self, stage: Stage, resume: bool) -> float | None:
        """Train ``stage.module`` for ``stage.steps`` (from its checkpoint if ``resume``),
        then load its best validated weights; returns the best validation score."""
        cfg = self.config
        lr_at = stage.lr_at or (
            lambda step, total: learning_rate(step, total, cfg.lr_max, cfg.lr_min)
        )
        optim = torch.optim.Adam(stage.params, lr=cfg.lr_max)
        start, best = self._resume(stage, optim) if resume else (0, None)
        if start < stage.steps:
            t_last = time.time()
            with progress_bar(range(start, stage.steps), stage.name, self.progress) as bar:
                for step in bar:
                    lr = lr_at(step, stage.steps)
                    for group in optim.param_groups:
                        group["lr"] = lr * group.get("lr_scale", 1.0)
                    stage.module.train()
                    loss, nonzero, radius = stage.step_loss(step, stage.steps)
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    optim.step()
                    val, best = self._validated(stage, step + 1, best)
                    now = time.time()
                    self._log(stage.name, step + 1, loss, nonzero, lr, radius, now - t_last, val)
                    t_last = now
                    if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == stage.steps:
                        self._checkpoint(stage, optim, step + 1, best)
        self._load_best(stage)
        return best

    def _resume(self, stage: Stage, optim: torch.optim.Optimizer) -> tuple[int, float | None]:
        ckpt = self.run.checkpoint(stage.name)
        if not ckpt.exists():
            return 0, None
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        stage.module.load_state_dict(state["model"])
        optim.load_state_dict(state["optim"])
        start, best = int(state["step"]), state["best"]
        best = None if best is None or np.isnan(best) else float(best)
        self.run.truncate_log(stage.name, start)
        logger.info("%s: resuming at step %d", stage.name, start)
        return start, best

    def _validated(
        self, stage: Stage, done: int, best: float | None
    ) -> tuple[float | None, float | None]:
        """Validate when due; keeps the weights of a new best. Returns (score, best)."""
        due = done % self.config.validation.every == 0 or done == stage.steps
        if stage.describe is None or not due:
            return None, best
        stage.module.eval()
        val = self.validate(stage.name, stage.describe)
        if val is not None and (best is None or val > best):
            best = val
            save_torch_atomic(
                self.run.best(stage.name),
                {"model": stage.module.state_dict(), "step": done, "val": val},
            )
        logger.info(
            "%s step %d: validation mean PCK@5 %.4f (best %.4f)",
            stage.name,
            done,
            val if val is not None else float("nan"),
            best if best is not None else float("nan"),
        )
        return val, best

    def _log(self, name, step, loss, nonzero, lr, radius, seconds, val) -> None:
        self.run.log(
            {
                "stage": name,
                "step": step,
                "loss": f"{loss.item():.5f}",
                "active": nonzero,
                "lr": f"{lr:.6g}",
                "radius": "" if radius is None else f"{radius:.3f}",
                "seconds": f"{seconds:.3f}",
                "val_pck5": "" if val is None else f"{val:.5f}",
            }
        )

    def _checkpoint(self, stage: Stage, optim, done: int, best: float | None) -> None:
        save_torch_atomic(
            self.run.checkpoint(stage.name),
            {
                "model": stage.module.state_dict(),
                "optim": optim.state_dict(),
                "step": done,
                "best": float("nan") if best is None else best,
            },
        )

    def _load_best(self, stage: Stage) -> None:
        """The best validated weights of a stage (the last ones without validation)."""
        best = self.run.best(stage.name)
        if best.exists():
            state = torch.load(best, map_location="cpu", weights_only=True)["model"]
            stage.module.load_state_dict(state)
