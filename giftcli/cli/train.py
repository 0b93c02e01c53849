"""``gift train``."""

from __future__ import annotations

from pathlib import Path

import click

from ..model.registry import PAPER_DESCRIPTOR, TRAINABLE
from ..model.xfeat import DESCRIPTOR_BLOCKS
from ..training.homography_modes import MOTION_MIXES
from ..training.samples import DOG_SIZES
from ..training.train_config import ModelChanges
from ..training.triplet_loss import MINING_RULES
from .network_options import precision_option
from .options import device_option, quiet_option
from .policy import fail, logger, setup_logging, usage_error
from .train_options import model_change_options


def _window_sizes(value: str) -> tuple[float, ...]:
    """``--window-sizes``: two or more increasing positive sizes, comma-separated."""
    try:
        sizes = tuple(float(v) for v in value.split(","))
    except ValueError:
        fail(f"--window-sizes: {value!r} is not a comma-separated list of numbers")
    if len(sizes) < 2 or min(sizes) <= 0 or list(sizes) != sorted(sizes):
        fail(f"--window-sizes: {value!r} needs 2+ increasing positive sizes")
    return sizes


@click.command()
@click.argument("image_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="weights file to write, e.g. weights/gift.pt (registered in its manifest)",
)
@click.option(
    "--model",
    type=click.Choice(sorted(TRAINABLE)),
    default=PAPER_DESCRIPTOR,
    show_default=True,
    help="the model whose weights to train (the paper's gift; the default descriptor, "
    "gift-xf-lite, is trained by distillation alone: see `make train`); gift-dw: gift with "
    "group windows at the detected scale and orientation",
)
@click.option(
    "--image-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="train on these images only (names relative to IMAGE_DIR)",
)
@click.option(
    "--exclude-list",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="never train on these images (e.g. benchmarks/validation_images.txt)",
)
@click.option(
    "--val-dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="validation pair set (gift bench make-synthetic output) for best-checkpoint selection",
)
@click.option(
    "--run-dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="checkpoints and logs [default: runs/<model>]",
)
@click.option(
    "--stage1-from",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="reuse a trained stage-1 extractor (runs/gift/stage1-extractor.pt)",
)
@click.option(
    "--stage2-from",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="start stage 2 from the group CNNs (and tuned blocks) of a weights file of "
    "this model (weights/gift-xf.pt)",
)
@click.option(
    "--loss-on",
    type=click.Choice(["descriptor", "embedding"]),
    default="descriptor",
    show_default=True,
    help="gift models: stage 2's loss and validation see the whole descriptor as read, or "
    "the group embedding alone (the shipped gift-xf's CNNs were trained so); the weights "
    "are read as the architecture says either way",
)
@click.option(
    "--freeze-embedder",
    is_flag=True,
    help="gift-xf: stage 2 trains the tuned backbone blocks alone, the group CNNs kept "
    "as --stage2-from has them",
)
@click.option(
    "--distill-steps",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="gift-xf-s, gift-xf-lite: steps of the stage after stage 2 that distils the patch "
    "backbone toward XFeat's features (the shipped ones had 3000 and 2400)",
)
@click.option(
    "--distill-lr",
    type=click.FloatRange(min=0.0, min_open=True),
    default=1e-4,
    show_default=True,
    help="the distillation stage's learning rate (constant)",
)
@click.option(
    "--distill-block",
    "distill_blocks",
    type=click.Choice(DESCRIPTOR_BLOCKS),
    multiple=True,
    help="gift-xf-s: a block of its patch backbone that distillation trains (repeatable; "
    "the weights file then carries each) [default: the architecture's, block_fusion]",
)
@click.option(
    "--distill-teacher-patch",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="distillation's targets: 0, XFeat's features on the whole image; N, XFeat's "
    "features on N px patches of the same extent (gift-xf-lite: 64)",
)
@click.option(
    "--stage1-steps",
    type=click.IntRange(min=0),
    default=1000,
    show_default=True,
    help="steps of stage 1 (the CNN on the warps; 0: none)",
)
@click.option(
    "--stage2-steps",
    type=click.IntRange(min=0),
    default=1000,
    show_default=True,
    help="steps of stage 2 (the group CNNs and any tuned blocks)",
)
@click.option(
    "--batch-size",
    type=click.IntRange(min=1),
    default=2,
    show_default=True,
    help="image pairs per step",
)
@click.option(
    "--width",
    type=click.IntRange(min=64),
    default=320,
    show_default=True,
    help="training image width (the authors used 640)",
)
@click.option(
    "--height",
    type=click.IntRange(min=48),
    default=240,
    show_default=True,
    help="training image height (the authors used 480)",
)
@click.option(
    "--num-points",
    type=click.IntRange(min=8),
    default=256,
    show_default=True,
    help="correspondences per pair (the authors used 512)",
)
@click.option(
    "--grid-interval",
    type=click.IntRange(min=2),
    help="negative-candidate grid spacing in px [default: 16 * width / 640, the "
    "authors' 16 px at 640]",
)
@click.option(
    "--val-every",
    type=click.IntRange(min=1),
    default=200,
    show_default=True,
    help="validate on --val-dir every N steps (the best step's weights are kept)",
)
@click.option(
    "--mining",
    type=click.Choice(MINING_RULES),
    default="random",
    show_default=True,
    help="negative: a random margin violator, or the last in raster order (reference)",
)
@click.option(
    "--motion",
    type=click.Choice(MOTION_MIXES),
    default="authors",
    show_default=True,
    help="homography mix: the reference's six modes, or half of them plus wide zooms and "
    "uniform turns over half (gift) or all (gift-r) of the circle",
)
@click.option(
    "--checkpoint-every",
    type=click.IntRange(min=1),
    default=25,
    show_default=True,
    help="save a checkpoint in --run-dir every N steps",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="seed of the samples and weights"
)
@click.option("--resume", is_flag=True, help="continue from the checkpoints in --run-dir")
@click.option(
    "--window-noise",
    type=(float, float),
    default=(0.1, 10.0),
    show_default=True,
    help="gift-dw: detector error of the simulated detections, std in octaves and degrees",
)
@model_change_options
@click.option(
    "--tune-backbone-block",
    "tune_blocks",
    type=click.Choice(DESCRIPTOR_BLOCKS),
    multiple=True,
    help="gift-xf: also train this block of XFeat's network in stage 2 (repeatable; "
    "the weights file then carries it) [default: the backbone stays frozen]",
)
@click.option(
    "--backbone-lr-scale",
    type=click.FloatRange(min=0.0, min_open=True),
    default=0.1,
    show_default=True,
    help="gift-xf: the tuned blocks' learning rate as a fraction of the group CNNs'",
)
@click.option(
    "--window-sizes",
    type=str,
    default=None,
    help="gift-dw: simulated detector diameters in px at evenly spaced quantiles, "
    "comma-separated (two values: log-uniform) [default: a fixed table, DoG's diameters "
    "at the 1-99 % quantiles measured once on the 111 images of the training pool: "
    + ",".join(f"{s:g}" for s in DOG_SIZES)
    + "]",
)
@device_option
@precision_option
@quiet_option
def train(
    image_dir: Path,
    output: Path,
    model: str,
    image_list: Path | None,
    exclude_list: Path | None,
    val_dir: Path | None,
    run_dir: Path | None,
    stage1_from: Path | None,
    stage2_from: Path | None,
    loss_on: str,
    freeze_embedder: bool,
    distill_steps: int,
    distill_lr: float,
    distill_blocks: tuple[str, ...],
    distill_teacher_patch: int,
    stage1_steps: int,
    stage2_steps: int,
    batch_size: int,
    width: int,
    height: int,
    num_points: int,
    grid_interval: int | None,
    val_every: int,
    mining: str,
    motion: str,
    checkpoint_every: int,
    seed: int,
    resume: bool,
    window_noise: tuple[float, float],
    changes: ModelChanges,
    tune_blocks: tuple[str, ...],
    backbone_lr_scale: float,
    window_sizes: str | None,
    device: str,
    precision: str,
    quiet: bool,
) -> None:
    """Training pairs are random homographies of the images under IMAGE_DIR; the recipe
    of the shipped weights is `make train` (docs/model.md)."""
    from ..io.images import list_images, read_name_list
    from ..model.precision import resolve_precision
    from ..runtime.devices import resolve_device
    from ..training.samples import SampleConfig
    from ..training.train_config import (
        DistillConfig,
        Stage1Config,
        Stage2Config,
        TrainConfig,
        TrainConfigError,
        ValidationConfig,
    )
    from ..training.trainer import Trainer

    setup_logging(quiet)
    names = list_images(image_dir, image_list)
    if exclude_list is not None:
        excluded = set(read_name_list(exclude_list))
        names = [n for n in names if n not in excluded]
    if len(names) < 2:
        fail(f"{image_dir}: training needs at least 2 images, found {len(names)}")
    sizes = DOG_SIZES if window_sizes is None else _window_sizes(window_sizes)
    config = TrainConfig(
        model=model,
        batch_size=batch_size,
        seed=seed,
        checkpoint_every=checkpoint_every,
        mining=mining,
        precision=resolve_precision(precision, resolve_device(device)),
        sample=SampleConfig(
            width=width,
            height=height,
            num_points=num_points,
            grid_interval=grid_interval or max(2, round(16 * width / 640)),
            modes=MOTION_MIXES[motion],
            window_noise=window_noise,
            window_sizes=sizes,
        ),
        validation=ValidationConfig(every=val_every),
        changes=changes,
        stage1=Stage1Config(steps=stage1_steps),
        stage2=Stage2Config(
            steps=stage2_steps,
            tune_blocks=tune_blocks,
            backbone_lr_scale=backbone_lr_scale,
            loss_on=loss_on,
            freeze_embedder=freeze_embedder,
        ),
        distill=DistillConfig(
            steps=distill_steps,
            lr=distill_lr,
            blocks=distill_blocks,
            teacher_patch=distill_teacher_patch,
        ),
    )
    try:
        trainer = Trainer(
            config,
            [image_dir / n for n in names],
            run_dir or Path("runs") / model,
            resolve_device(device),
            val_dir=val_dir,
            stage1_from=stage1_from,
            stage2_from=stage2_from,
            progress=not quiet,
        )
    except TrainConfigError as e:  # options the model does not have, or files it cannot use
        usage_error(f"--model {model}: {e}")
    result = trainer.train(output, resume=resume)
    logger.info(
        "wrote %s (sha256 %s); validation %s",
        output,
        result["sha256"],
        result["validation_mean_pck5"],
    )
