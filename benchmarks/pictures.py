"""``make pictures``: the pictures of the docs (``docs/img``), made by gift's own commands.

- ``matches_<descriptor>_<pair>.png``: ``gift viz matches`` of the default descriptor and
  of SIFT (DoG keypoints, mutual NN, verified inliers only) on a real pair of photos,
  OpenCV's sample ``box.png`` and ``box_in_scene.png`` (Debian's opencv-doc, Apache-2.0 /
  BSD; never trained or tuned on), upright and with the second photo rolled by 120 deg.
- ``sweep_rotation.png``, ``sweep_scale.png``: ``gift bench sweep`` of every shipped
  descriptor on the first four validation wallpapers (``make data``).

Takes a few minutes for the pairs and about half an hour for the sweeps on 2 CPU cores
(``--no-sweeps`` skips them).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from giftcli.cli import cli
from giftcli.features.presets import DEFAULT_SETTINGS
from giftcli.model.registry import REGISTRY

ROOT = Path(__file__).resolve().parents[1]
PAIR = ("box.png", "box_in_scene.png")
ROLL_DEG = 120.0
DESCRIPTORS = (DEFAULT_SETTINGS.descriptor, "sift")


def gift(*args: object) -> None:
    """Run one gift command in this process; stop the script if it fails."""
    try:
        cli.main([str(a) for a in args], prog_name="gift", standalone_mode=False)
    except Exception as e:  # noqa: BLE001 - a failed picture is reported, not hidden
        sys.exit(f"pictures: gift {' '.join(str(a) for a in args[:2])} failed: {e}")


def rolled(image: np.ndarray, degrees: float) -> np.ndarray:
    """The image turned by ``degrees`` about its centre on a canvas that holds all of it
    (white outside)."""
    h, w = image.shape[:2]
    turn = cv2.getRotationMatrix2D((w / 2, h / 2), degrees, 1.0)
    cos, sin = abs(turn[0, 0]), abs(turn[0, 1])
    size = (int(np.ceil(w * cos + h * sin)), int(np.ceil(w * sin + h * cos)))
    turn[:, 2] += (size[0] - w) / 2, (size[1] - h) / 2
    return cv2.warpAffine(image, turn, size, borderValue=(255, 255, 255))


def pair_pictures(opencv_data: Path, out: Path, work: Path) -> None:
    images = work / "images"
    images.mkdir()
    for name in PAIR:
        shutil.copy(opencv_data / name, images / name)
    turned = f"rolled_{PAIR[1]}"
    cv2.imwrite(str(images / turned), rolled(cv2.imread(str(opencv_data / PAIR[1])), ROLL_DEG))
    pairs = work / "pairs.txt"
    pairs.write_text(f"{PAIR[0]} {PAIR[1]}\n{PAIR[0]} {turned}\n")
    for descriptor in DESCRIPTORS:
        features, matches = work / f"{descriptor}.h5", work / f"{descriptor}-matches.h5"
        gift("extract", images, "-o", features, "--descriptor", descriptor, "-q")
        gift("match", features, "--pairs", pairs, "-o", matches, "-q")
        for label, second in (("upright", PAIR[1]), ("rolled", turned)):
            picture = out / f"matches_{descriptor}_{label}.png"
            gift("viz", "matches", images, features, matches, PAIR[0], second, "-o", picture)


def sweeps(out: Path, work: Path) -> None:
    """The sweeps' plots into ``out`` (their CSV files stay in ``work``)."""
    data = ROOT / "data" / "wallpapers"
    if not data.is_dir():
        sys.exit(f"pictures: {data}: not a directory; run `make data` first")
    shipped = [a for name in REGISTRY for a in ("--descriptor", name)]
    gift(
        "bench", "sweep", data, "--image-list", ROOT / "benchmarks" / "validation_images.txt",
        "--num-images", 4, *shipped, "--precision", "fp32", "--output-dir", work, "-q",
    )  # fmt: skip
    for plot in sorted(work.glob("sweep_*.png")):
        shutil.copy(plot, out / plot.name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--opencv-data",
        type=Path,
        required=True,
        help="opencv-doc's usr/share/doc/opencv-doc/examples/data (`make pictures` unpacks it)",
    )
    parser.add_argument("--output-dir", type=Path, default=ROOT / "docs" / "img")
    parser.add_argument("--no-sweeps", action="store_true", help="the match pictures only")
    args = parser.parse_args()
    missing = [n for n in PAIR if not (args.opencv_data / n).is_file()]
    if missing:
        sys.exit(f"pictures: {args.opencv_data}: no {', '.join(missing)}")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as work:
        pair_pictures(args.opencv_data, args.output_dir, Path(work))
        if not args.no_sweeps:
            sweeps(args.output_dir, Path(work))


if __name__ == "__main__":
    main()
