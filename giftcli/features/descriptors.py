"""Descriptors behind one interface: ``describe(image, keypoints) -> (N, D)``.

``gift`` and ``gift-r`` are the GIFT networks, ``vcnn`` the paper's vanilla-CNN
baseline and ``sift`` OpenCV's SIFT computed at the detector's keypoints (with their
DoG scale and orientation). Every descriptor is float32 and L2-normalised; learned
ones compute in the precision they were built with (giftcli/model/precision.py).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..io.images import to_gray
from ..model.descriptor_models import GIFTModel, VCNNModel
from ..model.networks import l2_normalize
from ..model.precision import DTYPES, resolve_precision
from ..model.weights import ARCHITECTURES, load_model
from .detectors import Keypoints

DESCRIPTORS = ("gift", "gift-dw", "gift-r", "vcnn", "sift")


class LearnedDescriptor:
    """A GIFT / GIFT-R / VCNN model used as a descriptor, in ``precision`` (fp32/bf16)."""

    def __init__(
        self, name: str, model: GIFTModel | VCNNModel, sha256: str, precision: str = "fp32"
    ) -> None:
        self.name = name
        self.model = model
        self.sha256 = sha256
        self.dim = model.dim
        self.precision = precision

    def describe(self, image: np.ndarray, keypoints: Keypoints) -> np.ndarray:
        """(H, W, 3) uint8 RGB image + keypoints -> (N, D) float32 descriptors."""
        sizes, angles = (keypoints.sizes, keypoints.angles) if keypoints.measured else (None, None)
        return self.model.describe(image, keypoints.xy, sizes, angles, dtype=DTYPES[self.precision])


class SIFTDescriptor:
    """OpenCV SIFT descriptors at given keypoints, L2-normalised floats."""

    name = "sift"
    dim = 128
    sha256 = ""
    precision = "fp32"

    def __init__(self) -> None:
        self.sift = cv2.SIFT_create(enable_precise_upscale=True)

    def describe(self, image: np.ndarray, keypoints: Keypoints) -> np.ndarray:
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        cv_kps = keypoints.to_cv()
        out_kps, desc = self.sift.compute(to_gray(image), cv_kps)
        if desc is None or len(out_kps) != len(cv_kps):
            raise RuntimeError("OpenCV SIFT dropped keypoints while describing them")
        return l2_normalize(torch.from_numpy(desc.astype(np.float32))).numpy()


def make_descriptor(
    name: str,
    device: torch.device | str = "cpu",
    weights: Path | None = None,
    precision: str = "auto",
) -> LearnedDescriptor | SIFTDescriptor:
    """Build a descriptor by registry name; learned ones load from the weights manifest.

    Args:
        name: one of :data:`DESCRIPTORS`.
        device: where learned models run.
        weights: a weights folder with a ``manifest.json`` (default: the shipped one).
        precision: ``auto``, ``fp32`` or ``bf16`` (see giftcli/model/precision.py).
    """
    precision = resolve_precision(precision, device)
    if name == "sift":
        return SIFTDescriptor()
    if name not in ARCHITECTURES:
        raise ValueError(f"unknown descriptor {name!r}; choose from {list(DESCRIPTORS)}")
    model, digest = load_model(name, device, weights)
    return LearnedDescriptor(name, model, digest, precision)
