"""How well DoG measures scale and orientation: its error against the true homography.

For every pair of a pair set (default: the training validation set, results/train_val),
DoG keypoints (1024) of image 0 are projected by the true homography; each one with a
unique image-1 keypoint within 1 px (no other image-1 keypoint at that spot, so the
duplicate-orientation detections do not pick their best angle) gives one error sample:
``log2(size1 / size0) - log2(local scale)`` in octaves and ``angle1 - angle0 - local
rotation`` in degrees. Prints quantiles per split; ``gift train --window-noise``
draws training windows with this error (docs/model.md).

Then, for the same points, how well ``gift-dw``'s scale windows line up for several
reference sizes r: the share of points whose image-1 window start minus image-0 window
start is within 0.25 / 0.5 level of the true shift (the homography's local scale). A
start clipped at level 0 or at the deepest level misses the shift.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from giftcli.data.homography_pairs import load_pairs
from giftcli.data.synthetic_views import project_points
from giftcli.features.detectors import DoGDetector
from giftcli.io.images import read_image
from giftcli.model.group_sampling import GIFT_GRID
from giftcli.model.group_windows import GroupWindow, window_starts
from giftcli.training.homography_modes import local_scale_rotation

ROOT = Path(__file__).resolve().parents[1]


REFERENCE_SIZES = (1.5, 2.0, 3.0, 4.5, 6.0)


def pair_errors(pair, detector: DoGDetector) -> tuple[np.ndarray, ...]:
    """Octave errors, degree errors, sizes 0, sizes 1 and true local scales of the
    uniquely re-detected keypoints of one pair."""
    k0 = detector.detect(read_image(pair.image0))
    k1 = detector.detect(read_image(pair.image1))
    if len(k0) == 0 or len(k1) == 0:
        return tuple(np.zeros(0) for _ in range(5))
    projected = project_points(pair.H_0to1, k0.xy.astype(np.float64))
    dist = np.linalg.norm(projected[:, None] - k1.xy[None].astype(np.float64), axis=2)
    near = dist < 1.0
    unique = (near.sum(1) == 1) & (near.sum(0)[dist.argmin(1)] == 1)
    i = np.flatnonzero(unique)
    j = dist[i].argmin(1)
    scale, angle = local_scale_rotation(pair.H_0to1, k0.xy[i].astype(np.float64))
    octaves = np.log2(k1.sizes[j] / k0.sizes[i]) - np.log2(scale)
    degrees = (k1.angles[j] - k0.angles[i] - angle + 180.0) % 360.0 - 180.0
    return octaves, degrees, k0.sizes[i], k1.sizes[j], scale


def window_alignment(sizes0, sizes1, scale, reference_size: float) -> np.ndarray:
    """Per point: image-1 minus image-0 scale-window start, minus the true shift (levels)."""
    window = GroupWindow("detector", reference_size=reference_size, interpolate=True)
    count = len(sizes0)
    start0, _ = window_starts(window, GIFT_GRID, window.depth, sizes0, None, count)
    start1, _ = window_starts(window, GIFT_GRID, window.depth, sizes1, None, count)
    return start1 - start0 - np.log2(scale) / np.log2(1.0 / GIFT_GRID.scale_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="?", type=Path, default=ROOT / "results" / "train_val")
    args = parser.parse_args()
    detector = DoGDetector(max_keypoints=1024)
    per_split: dict[str, list] = {}
    for pair in load_pairs(args.pairs):
        per_split.setdefault(pair.split, []).append(pair_errors(pair, detector))
    print(
        "split  points  |octave error| p50 p75 p90   |degree error| p50 p75 p90  std(oct) std(deg)"
    )
    everything = []
    for split, rows in sorted(per_split.items()):
        octv = np.concatenate([r[0] for r in rows])
        degs = np.concatenate([r[1] for r in rows])
        everything.append((octv, degs))
        qo = np.percentile(np.abs(octv), [50, 75, 90])
        qd = np.percentile(np.abs(degs), [50, 75, 90])
        print(
            f"{split:<6} {len(octv):6d}   {qo[0]:.3f} {qo[1]:.3f} {qo[2]:.3f}"
            f"        {qd[0]:5.1f} {qd[1]:5.1f} {qd[2]:5.1f}"
            f"     {octv.std():.3f}  {degs.std():5.1f}"
        )
    octv = np.concatenate([e[0] for e in everything])
    degs = np.concatenate([e[1] for e in everything])
    print(
        f"all    {len(octv):6d}   robust std (1.4826 MAD): {1.4826 * np.median(np.abs(octv)):.3f} "
        f"octaves, {1.4826 * np.median(np.abs(degs)):.1f} deg"
    )
    print("\nscale windows within 0.25 / 0.5 level of the true shift, per reference size r")
    print("split  " + "  ".join(f"r={r:<9g}" for r in REFERENCE_SIZES))
    for split, rows in sorted(per_split.items()):
        sizes0, sizes1, scale = (np.concatenate([r[k] for r in rows]) for k in (2, 3, 4))
        cells = []
        for r in REFERENCE_SIZES:
            err = np.abs(window_alignment(sizes0, sizes1, scale, r))
            cells.append(f"{np.mean(err < 0.25):.2f} / {np.mean(err < 0.5):.2f}")
        print(f"{split:<6} " + "  ".join(cells))


if __name__ == "__main__":
    main()
