"""Photometric augmentation of the reference recipe (5 of 6 effects, random order)."""

from __future__ import annotations

import cv2
import numpy as np


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) * rng.uniform(0.8, 1.2)  # brightness 0.2
    gray = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    x = (x - gray.mean()) * rng.uniform(0.5, 1.5) + gray.mean()  # contrast 0.5
    g = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)[..., None]
    x = (x - g) * rng.uniform(0.9, 1.1) + g  # saturation 0.1
    return np.clip(x, 0, 255).astype(np.uint8)


def _gaussian_noise(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    noise = rng.normal(0.0, rng.uniform(0, 10), img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def _speckle(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    p = rng.uniform(0, 0.0035)
    r = rng.random(img.shape[:2])
    out = img.copy()
    out[r < p / 2] = 0
    out[r > 1 - p / 2] = 255
    return out


def _additive_shade(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    for _ in range(20):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(1, max(2, w // 5))), int(rng.integers(1, max(2, h // 5))))
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    # the reference's 100-150 px kernel at 640 px width, scaled to this image
    k = int(rng.integers(100, 150) * w / 640) | 1
    shade = cv2.GaussianBlur(mask.astype(np.float32), (k, k), 0) / 255.0
    factor = 1.0 - rng.uniform(-0.5, 0.5) * shade[..., None]
    return np.clip(img * factor, 0, 255).astype(np.uint8)


def _motion_blur(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    size = int(rng.choice([1, 3]))
    if size == 1:
        return img
    kernel = np.zeros((size, size), np.float32)
    direction = rng.choice(["h", "v", "diag", "anti"])
    if direction == "h":
        kernel[size // 2] = 1
    elif direction == "v":
        kernel[:, size // 2] = 1
    elif direction == "diag":
        np.fill_diagonal(kernel, 1)
    else:
        np.fill_diagonal(np.fliplr(kernel), 1)
    yy, xx = np.mgrid[:size, :size] - size // 2
    kernel *= np.exp(-(xx**2 + yy**2) / (2 * (size / 2) ** 2))
    return cv2.filter2D(img, -1, kernel / kernel.sum())


EFFECTS = (_jitter, _gaussian_noise, _speckle, _additive_shade, _motion_blur, None)


def augment(img: np.ndarray, rng: np.random.Generator, num_effects: int = 5) -> np.ndarray:
    """Apply ``num_effects`` of the six effects (one is "none"), drawn without replacement."""
    for idx in rng.choice(len(EFFECTS), size=num_effects, replace=False):
        effect = EFFECTS[idx]
        if effect is not None:
            img = effect(img, rng)
    return img
