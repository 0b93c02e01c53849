"""Shared fixtures: seeded random weights and deterministic textured images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from giftcli.models import build_model
from giftcli.weights import ARCHITECTURES, register_weights


def make_texture(height: int = 240, width: int = 320, seed: int = 0) -> np.ndarray:
    """A deterministic (H, W, 3) uint8 RGB image with blobs, edges and corners at many scales."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        noise = rng.normal(0, 1, (height, width, 3)).astype(np.float32)
        img += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img = (img - img.min()) / (np.ptp(img) + 1e-6) * 200 + 20
    for _ in range(25):
        color = tuple(float(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 25)), color, -1)
        else:
            cv2.rectangle(
                img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), color, -1
            )
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def random_weights_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A weights folder with seeded random gift, gift-r and vcnn models in its manifest."""
    directory = tmp_path_factory.mktemp("weights")
    for i, name in enumerate(ARCHITECTURES):
        torch.manual_seed(i)
        register_weights(
            name,
            build_model(ARCHITECTURES[name]),
            directory / f"{name}.pt",
            {"note": "seeded random weights for tests"},
        )
    return directory


@pytest.fixture
def texture() -> np.ndarray:
    return make_texture()
