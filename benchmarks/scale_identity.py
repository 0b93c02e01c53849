"""Scale identity: how often a keypoint's nearest neighbour in a downscaled copy is itself.

Six 480x360 validation photos (benchmarks/validation_images.txt, centre crops), their 512
strongest DoG keypoints, and the same photos downscaled by ``f`` (``cv2.INTER_AREA``)
with the keypoints mapped by ``(x + 0.5) f - 0.5`` (and their DoG sizes by ``f``):
each descriptor describes both, and the score is the fraction of keypoints whose
nearest neighbour among the downscaled copy's descriptors is their own. The same
keypoints for every descriptor; duplicate DoG locations (one keypoint per orientation)
keep it below 100 % at f = 1 for descriptors that ignore orientation. Run by
``make bench``.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from giftcli.data.synthetic_views import crop_to_size
from giftcli.features.descriptors import load_descriptors
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import list_images, read_image

ROOT = Path(__file__).resolve().parents[1]
FACTORS = (1.0, 0.5, 0.25)
IMAGES, KEYPOINTS = 6, 512


def identity_rates(images: list[np.ndarray], descriptor, factors=FACTORS) -> list[float]:
    """Per factor, the fraction of keypoints whose nearest neighbour is their own copy."""
    detector = DoGDetector(max_keypoints=KEYPOINTS)
    rates = []
    for f in factors:
        hits = total = 0
        for image in images:
            keypoints = detector.detect(image)
            h, w = image.shape[:2]
            small = cv2.resize(image, (round(w * f), round(h * f)), interpolation=cv2.INTER_AREA)
            moved = replace(
                keypoints,
                xy=((keypoints.xy + 0.5) * f - 0.5).astype(np.float32),
                sizes=(keypoints.sizes * f).astype(np.float32),
            )
            d0 = descriptor.describe(image, keypoints)
            d1 = descriptor.describe(small, moved)
            hits += int(((d0 @ d1.T).argmax(1) == np.arange(len(d0))).sum())
            total += len(d0)
        rates.append(hits / total)
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, help="weights folder with a manifest.json")
    parser.add_argument("--descriptors", default="gift,gift-r,vcnn,sift")
    parser.add_argument("--precision", default="auto")
    args = parser.parse_args()
    data = ROOT / "data" / "wallpapers"
    names = list_images(data, ROOT / "benchmarks" / "validation_images.txt")[:IMAGES]
    images = [crop_to_size(read_image(data / n)) for n in names]
    descriptors, _ = load_descriptors(
        args.descriptors.split(","), "cpu", args.weights, args.precision
    )
    print(f"scale identity: {len(images)} photos, {KEYPOINTS} DoG keypoints, nearest neighbour")
    print("| descriptor | " + " | ".join(f"f = {f:g}" for f in FACTORS) + " |")
    print("|---|" + "---:|" * len(FACTORS))
    for descriptor in descriptors:
        rates = identity_rates(images, descriptor)
        print(f"| {descriptor.name} | " + " | ".join(f"{100 * r:.1f} %" for r in rates) + " |")


if __name__ == "__main__":
    main()
