"""The training loop: stage 1 (vanilla CNN, group-aligned loss), stage 2 (group CNNs).

``gift``/``gift-r``: stage 1 trains the extractor on GIFT's 5x5 grid with a triplet
loss on the raw group features, each element aligned by the pair's local scale and
rotation offsets; stage 2 freezes it and trains the bilinear group embedder with a
triplet loss on the 128-d descriptors. ``gift-r`` reuses the stage-1 extractor of
``gift`` (``stage1_from``), as the authors share it. ``vcnn`` trains the baseline
CNN with the descriptor loss for the same total number of steps.

Every run is seeded (sample k of a stage draws from ``rng([seed, stage, k])``), so a
resumed run continues exactly; checkpoints keep model, optimiser, step and the best
validation score, and the best-scoring weights are what gets shipped.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_write_text
from ..errors import GiftError
from ..group_features import group_features_from_warps
from ..group_sampling import GIFT_GRID, GroupGrid, warp_group
from ..models import (
    GIFTModel,
    ModelSettings,
    VCNNModel,
    build_model,
    cnn_descriptors,
    describe_with_cnn,
)
from ..networks import VanillaCNN
from ..precision import DTYPES
from ..progress import progress_bar
from ..weights import ARCHITECTURES, register_weights, save_torch_atomic
from .samples import ImagePool, SampleConfig, TrainingSample, make_sample, simulate_detections
from .schedule import exclusion_radius, learning_rate
from .triplet_loss import (
    MARGIN,
    exclusion_mask,
    mine_violator,
    squared_distances,
    triplet_loss,
)

logger = logging.getLogger("giftcli")

STAGE_IDS = {"stage1": 1, "stage2": 2, "vcnn": 3}

Mining = tuple[float, str, torch.Generator]
"""(margin, rule, generator) of the negative mining, see :func:`mine_violator`."""


class RunMismatchError(GiftError, ValueError):
    """``--resume`` with settings or images other than the run folder's."""


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


@dataclass
class TrainConfig:
    """Everything that defines a training run (written next to the weights)."""

    model: str = "gift"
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
    window_reference_size: float | None = None
    """Detector windows: the keypoint diameter (px) whose window starts at full
    resolution; None keeps the architecture's."""
    sample: SampleConfig = field(default_factory=SampleConfig)

    def model_settings(self) -> ModelSettings:
        """The architecture of ``model`` with this run's window settings."""
        settings = ARCHITECTURES[self.model]
        if self.window_reference_size is None:
            return settings
        if settings.window.mode != "detector":
            raise ValueError(f"{self.model} has fixed group windows: no reference size to set")
        window = replace(settings.window, reference_size=self.window_reference_size)
        return replace(settings, window=window)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sample"]["modes"] = {m["name"]: m["probability"] for m in d["sample"]["modes"]}
        return d


def _match_cells(sample: TrainingSample, device: torch.device) -> torch.Tensor:
    origin = sample.grid1[0]
    cells = (sample.points1 - origin) / sample.grid_step
    return torch.as_tensor(cells, dtype=torch.float32, device=device)


def _stage1_terms(
    extractor: VanillaCNN,
    sample: TrainingSample,
    grid: GroupGrid,
    radius: float,
    mining: Mining,
    device: torch.device,
    dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Triplet terms on raw group features, every group element aligned by the offsets."""
    n = len(sample.points0)
    warps0 = warp_group(sample.image0, sample.points0, grid)
    g0 = group_features_from_warps(extractor, warps0, device, dtype=dtype)
    points1 = np.concatenate([sample.points1, sample.grid1])
    warps1 = warp_group(sample.image1, points1, grid)
    g1 = group_features_from_warps(extractor, warps1, device, dtype=dtype)
    anchors_src, positives, candidates = g0.permute(0, 2, 3, 1), g1[:n], g1[n:]
    positives = positives.permute(0, 2, 3, 1)  # (N, S, R, C)
    candidates = candidates.permute(0, 2, 3, 1)  # (G, S, R, C)
    ns, nr = grid.num_scales, grid.num_rotations
    ds = torch.as_tensor(sample.scale_offset, device=device)[:, None, None]
    dr = torch.as_tensor(sample.rotation_offset, device=device)[:, None, None]
    s_src = torch.arange(ns, device=device)[None, :, None] + ds
    r_src = torch.arange(nr, device=device)[None, None, :] + dr
    valid = (s_src >= 0) & (s_src < ns)
    if grid.cyclic:
        r_src = r_src % nr
    else:
        valid = valid & (r_src >= 0) & (r_src < nr)
    idx = torch.arange(n, device=device)[:, None, None]
    anchors = anchors_src[idx, s_src.clamp(0, ns - 1), r_src.clamp(0, nr - 1)]  # (N, S, R, C)
    excluded = exclusion_mask(_match_cells(sample, device), sample.grid_shape, radius)
    d_pos2_all = (anchors - positives).pow(2).sum(-1)  # (N, S, R)
    pos_terms, neg_terms, actives = [], [], []
    for s in range(ns):
        for r in range(nr):
            a, cand = anchors[:, s, r], candidates[:, s, r]
            d_pos2 = d_pos2_all[:, s, r]
            with torch.no_grad():
                d_neg2 = squared_distances(a, cand)
            sel, active = mine_violator(d_pos2.detach(), d_neg2, excluded, *mining)
            pos_terms.append(d_pos2)
            neg_terms.append((a - cand[sel]).pow(2).sum(-1))
            actives.append(active & valid[:, s, r])
    return torch.cat(pos_terms), torch.cat(neg_terms), torch.cat(actives)


def _descriptor_terms(
    e0: torch.Tensor,
    e1: torch.Tensor,
    cand: torch.Tensor,
    embed_selected,
    sample: TrainingSample,
    radius: float,
    mining: Mining,
    device: torch.device,
):
    """Triplet terms on descriptors; ``embed_selected(index)`` gives negatives with grad."""
    d_pos2 = (e0 - e1).pow(2).sum(-1)
    excluded = exclusion_mask(_match_cells(sample, device), sample.grid_shape, radius)
    d_neg2 = squared_distances(e0.detach(), cand)
    sel, active = mine_violator(d_pos2.detach(), d_neg2, excluded, *mining)
    neg = embed_selected(sel)
    return d_pos2, (e0 - neg).pow(2).sum(-1), active


def _stage2_terms(
    model: GIFTModel,
    sample: TrainingSample,
    radius,
    mining,
    side_rng: np.random.Generator,
    config: SampleConfig,
    device,
    dtype,
):
    """Descriptor triplet terms; ``detector`` windows are placed by simulated detections."""
    n = len(sample.points0)
    sizes0 = angles0 = sizes1 = angles1 = None
    if model.settings.window.mode == "detector":
        det = simulate_detections(sample, config, side_rng)
        sizes0, angles0, sizes1, angles1 = det.sizes0, det.angles0, det.sizes1, det.angles1
    points1 = np.concatenate([sample.points1, sample.grid1])
    g0 = model.window_features(sample.image0, sample.points0, sizes0, angles0, dtype=dtype)
    g1 = model.window_features(sample.image1, points1, sizes1, angles1, dtype=dtype)
    g0, g1 = g0.to(dtype), g1.to(dtype)
    with torch.no_grad():
        cand = model.embedder(g1[n:])
    e0, e1 = model.embedder(g0), model.embedder(g1[:n])
    return _descriptor_terms(
        e0, e1, cand, lambda sel: model.embedder(g1[n:][sel]), sample, radius, mining, device
    )


def _vcnn_terms(model: VCNNModel, sample: TrainingSample, radius, mining, device, dtype):
    n = len(sample.points0)
    e0 = cnn_descriptors(model.extractor, sample.image0, sample.points0, dtype)
    both = cnn_descriptors(
        model.extractor, sample.image1, np.concatenate([sample.points1, sample.grid1]), dtype
    )
    e1, cand = both[:n], both[n:]
    return _descriptor_terms(
        e0, e1, cand.detach(), lambda sel: cand[sel], sample, radius, mining, device
    )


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
        progress: bool = True,
    ) -> None:
        if config.model not in ARCHITECTURES:
            raise ValueError(f"unknown model {config.model!r}; choose from {sorted(ARCHITECTURES)}")
        self.config = config
        self.image_paths = [Path(p) for p in image_paths]
        self.run_dir = Path(run_dir)
        self.device = device
        self.stage1_from = stage1_from
        self.progress = progress
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.val_pairs = self._load_val(val_dir) if val_dir else []
        self.pool: ImagePool | None = None

    def _load_val(self, val_dir: Path) -> list:
        from ..pair_sets import load_pairs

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
        from ..detectors import DoGDetector
        from ..pck import evaluate_pck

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

    # ----------------------------------------------------------------- checkpoints
    def _ckpt_path(self, stage: str) -> Path:
        return self.run_dir / f"{stage}-last.pt"

    def _best_path(self, stage: str) -> Path:
        return self.run_dir / f"{stage}-best.pt"

    def _log(self, row: dict) -> None:
        path = self.run_dir / "log.csv"
        new = not path.exists()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _truncate_log(self, stage: str, step: int) -> None:
        """Drop log rows past the checkpoint being resumed from."""
        path = self.run_dir / "log.csv"
        if not path.exists():
            return
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if not (r["stage"] == stage and int(r["step"]) > step)]
        if keep:
            out = io.StringIO()
            writer = csv.DictWriter(out, fieldnames=list(keep[0]))
            writer.writeheader()
            writer.writerows(keep)
            atomic_write_text(path, out.getvalue())

    # ----------------------------------------------------------------- loop
    def _run_stage(
        self,
        stage: str,
        module: torch.nn.Module,
        params,
        steps: int,
        terms_fn,
        val_fn,
        resume: bool,
    ) -> float | None:
        cfg = self.config
        optim = torch.optim.Adam(params, lr=cfg.lr_max)
        start, best = 0, None
        ckpt = self._ckpt_path(stage)
        if resume and ckpt.exists():
            state = torch.load(ckpt, map_location="cpu", weights_only=True)
            module.load_state_dict(state["model"])
            optim.load_state_dict(state["optim"])
            start, best = int(state["step"]), state["best"]
            best = None if best is None or np.isnan(best) else float(best)
            self._truncate_log(stage, start)
            logger.info("%s: resuming at step %d", stage, start)
        if start >= steps:
            return best
        if self.pool is None:
            self.pool = ImagePool(self.image_paths, cfg.pool_max_side)
        grid_step = GIFT_GRID.scale_step
        stage_id = STAGE_IDS[stage]
        t_last = time.time()
        with progress_bar(range(start, steps), stage, self.progress) as bar:
            for step in bar:
                lr = learning_rate(step, steps, cfg.lr_max, cfg.lr_min)
                radius = exclusion_radius(step, steps)
                for group in optim.param_groups:
                    group["lr"] = lr
                module.train()
                pos, neg, act = [], [], []
                for b in range(cfg.batch_size):
                    rng = np.random.default_rng([cfg.seed, stage_id, step, b])
                    sample = None
                    while sample is None:
                        index = int(rng.integers(len(self.pool)))
                        sample = make_sample(self.pool, index, cfg.sample, rng, grid_step)
                    mining_rng = torch.Generator().manual_seed(int(rng.integers(2**62)))
                    side_rng = np.random.default_rng([cfg.seed, stage_id, step, b, 1])
                    mining = (cfg.margin, cfg.mining, mining_rng)
                    p, n, a = terms_fn(sample, radius, mining, side_rng)
                    pos.append(p)
                    neg.append(n)
                    act.append(a)
                loss, nonzero = triplet_loss(
                    torch.cat(pos), torch.cat(neg), torch.cat(act), cfg.margin
                )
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
                            self._best_path(stage),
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
                self._log(
                    {
                        "stage": stage,
                        "step": done,
                        "loss": f"{loss.item():.5f}",
                        "active": nonzero,
                        "lr": f"{lr:.6g}",
                        "radius": f"{radius:.3f}",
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
        best = self._best_path(stage)
        if best.exists():
            module.load_state_dict(torch.load(best, map_location="cpu", weights_only=True)["model"])

    def _check_same_run(self, config_text: str, data_text: str) -> None:
        """Refuse to resume a run folder that was started with other settings or images."""
        for name, text in (("config.json", config_text), ("data_list.txt", data_text)):
            path = self.run_dir / name
            if not path.exists() or path.read_text() == text:
                continue
            if name == "config.json":
                old, new = _flatten(json.loads(path.read_text())), _flatten(json.loads(text))
                changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
                what = ", ".join(f"{k}: {old.get(k)} -> {new.get(k)}" for k in changed[:3])
            else:
                what = "another list of training images"
            raise RunMismatchError(
                f"{self.run_dir}: cannot resume, the run was started with other settings "
                f"({what}); use a new --run-dir or the original command"
            )

    def train(self, output: Path, resume: bool = False) -> dict:
        """Train every stage, register the best weights at ``output``; returns provenance."""
        cfg = self.config
        torch.manual_seed(cfg.seed)
        model = build_model(cfg.model_settings()).to(self.device)
        dtype = DTYPES[cfg.precision]
        config_text = json.dumps(cfg.to_dict(), indent=2)
        data_text = "\n".join(str(p) for p in self.image_paths) + "\n"
        if resume:
            self._check_same_run(config_text, data_text)
        atomic_write_text(self.run_dir / "config.json", config_text)
        atomic_write_text(self.run_dir / "data_list.txt", data_text)
        t0 = time.time()
        scores: dict[str, float | None] = {}
        if isinstance(model, VCNNModel):
            steps = cfg.stage1_steps + cfg.stage2_steps
            scores["vcnn"] = self._run_stage(
                "vcnn",
                model,
                model.parameters(),
                steps,
                lambda s, r, m, _: _vcnn_terms(model, s, r, m, self.device, dtype),
                lambda img, kp: describe_with_cnn(model.extractor, img, kp.xy, dtype),
                resume,
            )
            self._finish_stage("vcnn", model)
        else:
            if self.stage1_from is not None:
                state = torch.load(self.stage1_from, map_location="cpu", weights_only=True)
                model.extractor.load_state_dict(state["model"])
                logger.info("stage 1: extractor taken from %s", self.stage1_from)
            else:
                scores["stage1"] = self._run_stage(
                    "stage1",
                    model.extractor,
                    model.extractor.parameters(),
                    cfg.stage1_steps,
                    lambda s, r, m, _: _stage1_terms(
                        model.extractor, s, GIFT_GRID, r, m, self.device, dtype
                    ),
                    lambda img, kp: describe_with_cnn(model.extractor, img, kp.xy, dtype),
                    resume,
                )
                self._finish_stage("stage1", model.extractor)
                save_torch_atomic(
                    self.run_dir / "stage1-extractor.pt", {"model": model.extractor.state_dict()}
                )
            model.extractor.requires_grad_(False)
            scores["stage2"] = self._run_stage(
                "stage2",
                model.embedder,
                model.embedder.parameters(),
                cfg.stage2_steps,
                lambda s, r, m, side: _stage2_terms(
                    model, s, r, m, side, cfg.sample, self.device, dtype
                ),
                lambda img, kp: model.describe(img, kp.xy, kp.sizes, kp.angles, dtype=dtype),
                resume,
            )
            self._finish_stage("stage2", model.embedder)
        model.eval()
        provenance = {
            "config": cfg.to_dict(),
            "num_images": len(self.image_paths),
            "train_seconds_this_run": round(time.time() - t0, 1),
            "validation_mean_pck5": scores,
            "stage1_from": str(self.stage1_from) if self.stage1_from else None,
            "device": str(self.device),
        }
        digest = register_weights(cfg.model, model.cpu(), output, provenance)
        provenance["sha256"] = digest
        atomic_write_text(
            Path(output).with_suffix(".train.json"),
            json.dumps({**provenance, "data_list": [str(p) for p in self.image_paths]}, indent=2),
        )
        return provenance
