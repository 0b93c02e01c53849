"""One DoG keypoint per location: what it changes for gift (docs/evaluation.md).

OpenCV's DoG returns a keypoint once per dominant orientation; for orientation-free
descriptors the copies are identical. Prints how many there are on the demo scene, the
demo's pose numbers with every orientation and with one keypoint per position, and PCK@5
on a pair set.

Usage: python benchmarks/dog_duplicates.py [PAIR_SET] (default: results/train_val)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import giftcli
from giftcli.data.homography_pairs import load_pairs
from giftcli.evaluation.pck import evaluate_pck
from giftcli.features.detectors import DoGDetector
from giftcli.features.extraction import extract_features, provenance
from giftcli.io.features_file import H5FeatureSink
from giftcli.io.images import list_images, read_image

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "benchmarks" / "demo_scene"


def copies(images: Path, budget: int) -> tuple[float, float]:
    """Fractions of exact copies among all DoG keypoints and among the ``budget`` strongest."""
    counts = np.zeros(4)
    for name in list_images(images):
        image = read_image(images / name)
        for i, keep in enumerate((0, budget)):
            xy = DoGDetector(max_keypoints=keep).detect(image).xy
            counts[2 * i : 2 * i + 2] += len(xy), len(np.unique(xy, axis=0))
    return 1 - counts[1] / counts[0], 1 - counts[3] / counts[2]


def demo_poses(descriptor, one_per_location: bool) -> tuple[float, ...]:
    """Mean matches, mean inliers, median rotation error and AUC@5/10/20 on the demo scene."""
    with tempfile.TemporaryDirectory() as tmp:
        detector = DoGDetector(max_keypoints=2048, one_per_location=one_per_location)
        features = Path(tmp) / "features.h5"
        sink = H5FeatureSink(features, provenance(detector, descriptor, 640))
        extract_features(SCENE / "images", sink, detector, descriptor, 640)
        matches = giftcli.match(features, Path(tmp) / "matches.h5").output
        report = giftcli.evaluate_poses(
            SCENE, Path(tmp) / "pose", features=features, matches=matches
        )
    s = report.summaries[SCENE.name]
    matched = float(np.mean([r.num_matches for r in report.results]))
    return (
        matched,
        s["mean_inliers"],
        s["median_err_R_deg"],
        *(s[f"auc_{t}deg"] for t in (5, 10, 20)),
    )


def main() -> None:
    pair_set = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "results" / "train_val"
    gift = giftcli.load_descriptor("gift", "cpu")
    every, strongest = copies(SCENE / "images", 2048)
    print(f"DoG copies on the demo views: {every:.1%} of all keypoints, {strongest:.1%} of 2048")
    print("\none per location  matches  inliers  median rot err  AUC@5  AUC@10  AUC@20")
    for one in (False, True):
        m, n, e, *auc = demo_poses(gift, one)
        print(f"{one!s:16}  {m:7.1f}  {n:7.1f}  {e:14.3f}  " + "  ".join(f"{a:.1%}" for a in auc))
    pairs = load_pairs(pair_set)
    print(f"\nPCK@5 (%) of gift, DoG 1024, {len(pairs)} pairs of {pair_set}")
    for one in (False, True):
        detector = DoGDetector(max_keypoints=1024, one_per_location=one)
        summary = evaluate_pck(pairs, detector, [gift]).summary()["gift"]
        cells = [
            f"{k} {100 * v['pck@5']:.1f}" for k, v in summary.items() if v["pck@5"] is not None
        ]
        print(f"one per location {one}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
