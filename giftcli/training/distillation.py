"""Distillation of a keypoint-patch backbone: the patches learn a teacher's feature.

A keypoint patch (giftcli/model/keypoint_patches.py) bounds the context that XFeat's
feature sees, which is what keeps it under a zoom into a crop; the published XFeat, run
on the whole image, is what learned from real multi-view photos. The distillation stage
trains the ``patch.blocks`` of the model's patch backbone (a copy of the published one,
its BatchNorm statistics kept) so that its feature on each keypoint's patch gives the
teacher's feature of the same point: the published XFeat's on the whole image, or its
feature on a larger patch of the same extent (a student on smaller, cheaper patches).

One step: one training image (a :data:`giftcli.data.synthetic_views.SYNTHETIC_SIZE`
centre crop), its :data:`KEYPOINTS` strongest DoG keypoints (positions deduplicated;
images with fewer than :data:`MIN_KEYPOINTS` are not used) and the warps' backbone's
whole-image features at them, the targets (computed once per image); a second view from
the ``illum``, ``view`` and ``es`` generators in turn (and ``er`` where the patches turn
with the detected angles), a random illumination change on half of the warped views.
The keypoints are projected into it, their diameters scaled by the homography's local
scale and their angles turned by its local rotation
(:func:`giftcli.training.homography_modes.local_scale_rotation`), and both views'
diameters (and angles) jittered as a detector errs (:data:`SOURCE_JITTER`,
:data:`VIEW_JITTER`). The loss is InfoNCE at temperature :data:`TEMPERATURE`: each
view's patch features against the targets of all the image's keypoints, the true
keypoint the class.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..data.synthetic_views import (
    SYNTHETIC_SIZE,
    change_illumination,
    crop_to_size,
    project_points,
    synthesize_view,
)
from ..features.detectors import DoGDetector
from ..io.images import read_image
from ..model.descriptor_models import GIFTModel
from ..model.keypoint_patches import patch_features
from ..model.xfeat import image_descriptors
from ..types import Keypoints
from .homography_modes import local_scale_rotation

logger = logging.getLogger("giftcli")

KEYPOINTS = 384
"""DoG keypoints per training image (the strongest)."""
MIN_KEYPOINTS = 64
"""Images with fewer keypoints than this are not used."""
TEMPERATURE = 0.05
"""InfoNCE temperature on cosine similarities."""
SOURCE_JITTER = (0.1, 5.0)
"""Detector error simulated on the training image: std of the diameter in octaves and of
the angle in degrees."""
VIEW_JITTER = (0.15, 10.0)
"""The same on the second view."""


@dataclass
class DistillationImage:
    """A training image with its keypoints and the target features at them."""

    image: np.ndarray
    keypoints: Keypoints
    targets: torch.Tensor


def distillation_images(
    model: GIFTModel, paths: list[Path], teacher_patch: int = 0
) -> list[DistillationImage]:
    """The usable training images, with the targets of the model's warps' backbone (the
    published XFeat): its feature on the whole image, or with ``teacher_patch`` on each
    keypoint's patch of that many px (the model's extent, turned as its patches turn)."""
    detector = DoGDetector(max_keypoints=KEYPOINTS)
    out = []
    for path in paths:
        image = crop_to_size(read_image(path))
        keypoints = detector.detect(image)
        _, first = np.unique(keypoints.xy, axis=0, return_index=True)
        keypoints = keypoints.subset(np.sort(first))
        if len(keypoints) < MIN_KEYPOINTS:
            continue
        with torch.no_grad():
            targets = _targets(model, image, keypoints, teacher_patch)
        out.append(DistillationImage(image, keypoints, targets))
    logger.info(
        "distillation: %d of %d images have %d+ DoG keypoints",
        len(out),
        len(paths),
        MIN_KEYPOINTS,
    )
    return out


def _targets(
    model: GIFTModel, image: np.ndarray, keypoints: Keypoints, teacher_patch: int
) -> torch.Tensor:
    if not teacher_patch:
        return image_descriptors(model.extractor.net, image, keypoints.xy)
    reading = replace(model.settings.patch, size=teacher_patch, blocks=())
    angles = keypoints.angles if model.patches_turn else None
    return patch_features(model.extractor, image, keypoints.xy, keypoints.sizes, angles, reading)


def distillation_loss(
    model: GIFTModel, item: DistillationImage, step: int, rng: np.random.Generator
) -> tuple[torch.Tensor, int]:
    """The InfoNCE loss of one step (the split is chosen by ``step``) and the number of
    keypoints it saw in the second view."""
    splits = ("illum", "view", "es", "er") if model.patches_turn else ("illum", "view", "es")
    split = splits[step % len(splits)]
    view, h = synthesize_view(split, item.image, rng)
    if split != "illum" and rng.random() < 0.5:
        view = change_illumination(view, rng)
    kp = item.keypoints
    xy = kp.xy.astype(np.float64)
    xy1 = project_points(h, xy)
    width, height = SYNTHETIC_SIZE
    inside = np.flatnonzero(
        (xy1[:, 0] >= 0) & (xy1[:, 0] < width) & (xy1[:, 1] >= 0) & (xy1[:, 1] < height)
    )
    n = len(kp)
    scale, turn = local_scale_rotation(h, xy)
    sizes0 = kp.sizes * 2.0 ** rng.normal(0.0, SOURCE_JITTER[0], n)
    sizes1 = kp.sizes * scale * 2.0 ** rng.normal(0.0, VIEW_JITTER[0], n)
    angles0 = angles1 = None
    if model.patches_turn:
        angles0 = (kp.angles + rng.normal(0.0, SOURCE_JITTER[1], n)) % 360.0
        angles1 = (kp.angles + turn + rng.normal(0.0, VIEW_JITTER[1], n)) % 360.0
        angles0, angles1 = angles0.astype(np.float32), angles1[inside].astype(np.float32)
    f0 = model.patch_part(item.image, kp.xy, sizes0.astype(np.float32), angles0)
    f1 = model.patch_part(
        view, xy1[inside].astype(np.float32), sizes1[inside].astype(np.float32), angles1
    )
    targets = item.targets.to(f0.device).t()
    loss = F.cross_entropy(f0 @ targets / TEMPERATURE, torch.arange(n, device=f0.device))
    if len(inside):  # a view can lose every keypoint past its borders
        labels = torch.from_numpy(inside).to(f0.device)
        loss = loss + F.cross_entropy(f1 @ targets / TEMPERATURE, labels)
    return loss, len(inside)
