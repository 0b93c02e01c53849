"""Descriptors behind one interface: ``describe(image, keypoints) -> (N, D)``.

``gift`` and ``gift-r`` are the GIFT networks, ``gift-dw`` GIFT with its group windows
placed by each keypoint's detected scale and orientation, ``gift-s`` the same weights
with the scale window alone (upright), ``gift-xf`` the same group machinery on XFeat's
pretrained descriptor map, ``gift-xf-fast`` its patch and group centre without the group
CNNs on 4 quarter turns, ``gift-xf-lite`` (the default) the same with 32 px patches read by
a network distilled from the 64 px ones, ``gift-xf-s`` gift-xf's upright counterpart (with a
patch backbone distilled for upright patches and XFeat's own feature), ``vcnn`` the
paper's vanilla-CNN baseline, ``xfeat`` XFeat's own descriptors (upright, read at the keypoints) and
``sift`` OpenCV's SIFT computed at the detector's keypoints (with their DoG scale and
orientation). Every descriptor is float32 and L2-normalised;
learned ones compute in the precision they were built with (giftcli/model/precision.py).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from ..io.images import to_gray
from ..model.descriptor_models import GIFTModel, VCNNModel, model_inputs
from ..model.model_settings import GROUP_KIND
from ..model.networks import l2_normalize
from ..model.precision import DTYPES, resolve_precision
from ..model.registry import SIFT_PEER, XFEAT_PEER, descriptor_spec
from ..model.weights import WeightsError, load_model, load_xfeat_net
from ..model.xfeat import XFEAT, XFeatNet, image_descriptors
from ..runtime.devices import resolve_device
from ..types import Keypoints
from .presets import DEFAULT_SETTINGS

logger = logging.getLogger("giftcli")


def as_keypoints(keypoints: Keypoints | np.ndarray) -> Keypoints:
    """Keypoints as they are, or (N, 2) positions as upright, unmeasured keypoints."""
    return keypoints if isinstance(keypoints, Keypoints) else Keypoints.from_xy(keypoints)


class LearnedDescriptor:
    """A GIFT / GIFT-R / GIFT-DW / VCNN model used as a descriptor, in ``precision``."""

    def __init__(
        self, name: str, model: GIFTModel | VCNNModel, sha256: str, precision: str = "fp32"
    ) -> None:
        self.name = name
        self.model = model
        self.sha256 = sha256
        self.dim = model.dim
        self.precision = precision
        model.set_precision(DTYPES[precision])
        settings = model.settings
        self.uses_orientation = settings.kind == GROUP_KIND and settings.window.follows_orientation(
            settings.grid
        )
        """Whether the descriptor depends on the keypoints' detected orientation; the
        others give one descriptor per position."""

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def describe(self, image: np.ndarray, keypoints: Keypoints | np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB image + keypoints (or (N, 2) positions) -> (N, D) float32."""
        return model_descriptors(self.model, image, keypoints)


@torch.no_grad()
def model_descriptors(
    model: GIFTModel | VCNNModel, image: np.ndarray, keypoints: Keypoints | np.ndarray
) -> np.ndarray:
    """A learned model's forward on numpy input: (H, W, 3) uint8 RGB + keypoints (or
    (N, 2) positions) -> (N, D) float32; measured sizes and angles place its group
    windows and patches, in the precision the model was set to."""
    keypoints = as_keypoints(keypoints)
    placed = (keypoints.sizes, keypoints.angles) if keypoints.measured else (None, None)
    out = model(*model_inputs(image, keypoints.xy, *placed))
    return out.cpu().numpy().astype(np.float32)


class SIFTDescriptor:
    """OpenCV SIFT descriptors at given keypoints, L2-normalised floats."""

    name = SIFT_PEER
    dim = 128
    sha256 = ""
    precision = "fp32"
    uses_orientation = True
    device = torch.device("cpu")

    def __init__(self) -> None:
        self.sift = cv2.SIFT_create(enable_precise_upscale=True)

    def describe(self, image: np.ndarray, keypoints: Keypoints | np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB image + keypoints (or (N, 2) positions) -> (N, 128) float32."""
        keypoints = as_keypoints(keypoints)
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        cv_kps = keypoints.to_cv()
        out_kps, desc = self.sift.compute(to_gray(image), cv_kps)
        if desc is None or len(out_kps) != len(cv_kps):
            raise RuntimeError("OpenCV SIFT dropped keypoints while describing them")
        return l2_normalize(torch.from_numpy(desc.astype(np.float32))).numpy()


class XFeatDescriptor:
    """XFeat's published descriptors (upright, 64-d) read at given keypoints.

    Its descriptor map of the image resized to a multiple of 32 px, sampled as XFeat
    samples it (:func:`giftcli.model.xfeat.sample_descriptors`); keypoint sizes and
    angles are not used.
    """

    name = XFEAT
    dim = 64
    precision = "fp32"
    uses_orientation = False

    def __init__(self, net: XFeatNet, sha256: str) -> None:
        self.net = net
        self.sha256 = sha256

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    @torch.no_grad()
    def describe(self, image: np.ndarray, keypoints: Keypoints | np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB image + keypoints (or (N, 2) positions) -> (N, 64) float32."""
        keypoints = as_keypoints(keypoints)
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        return image_descriptors(self.net, image, keypoints.xy).cpu().numpy().astype(np.float32)


AnyDescriptor = LearnedDescriptor | XFeatDescriptor | SIFTDescriptor
"""What :func:`load_descriptor` builds."""


def load_descriptor(
    name: str = DEFAULT_SETTINGS.descriptor,
    device: torch.device | str = "auto",
    weights: Path | None = None,
    precision: str = "auto",
) -> AnyDescriptor:
    """Build a descriptor by name (:mod:`giftcli.model.registry`); learned ones load from
    the weights manifest.

    Args:
        name: one of :data:`giftcli.model.registry.DESCRIPTORS`.
        device: ``auto``, ``cpu``, ``cuda`` or a torch device: where learned models run.
        weights: a weights folder with a ``manifest.json`` (default: the shipped one).
        precision: ``auto``, ``fp32`` or ``bf16`` (see giftcli/model/precision.py).

    Raises:
        ValueError: an unknown name.
        WeightsError: the weights are missing or do not fit.
    """
    spec = descriptor_spec(name)
    device = resolve_device(device)
    precision = resolve_precision(precision, device)
    if spec.family == SIFT_PEER:
        return SIFTDescriptor()
    if spec.family == XFEAT_PEER:
        return XFeatDescriptor(*load_xfeat_net(device, weights))
    model, digest = load_model(name, device, weights)
    return LearnedDescriptor(name, model, digest, precision)


def load_descriptors(
    names: list[str], device: torch.device | str, weights: Path | None, precision: str = "auto"
) -> tuple[list[AnyDescriptor], dict[str, str]]:
    """Build the named descriptors; those whose weights cannot be loaded are set aside.

    Returns:
        ``(descriptors, unavailable)`` with ``unavailable`` mapping a name to the
        one-line reason (logged as a warning), so that a benchmark goes on without it.

    Raises:
        ValueError: an unknown name.
        DeviceError: a device that is not there.
    """
    device = resolve_device(device)
    descriptors, unavailable = [], {}
    for name in dict.fromkeys(names):
        try:
            descriptors.append(load_descriptor(name, device, weights, precision))
        except WeightsError as e:
            unavailable[name] = str(e)
            logger.warning("%s: not evaluated: %s", name, e)
    return descriptors, unavailable
