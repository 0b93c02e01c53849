"""Training inputs from the wallpaper packages: the training list and a validation pair set.

Writes data/train_images.txt (every wallpaper group without a held-out image, see
giftcli.data.wallpapers) and results/train_val/ (13 seeded pairs per split from the held-out
images of benchmarks/validation_images.txt; er over the full circle, as in the paper).
"""

from __future__ import annotations

from pathlib import Path

from giftcli.data.homography_pairs import write_synthetic_set
from giftcli.data.synthetic_views import SPLITS
from giftcli.data.wallpapers import split_wallpapers
from giftcli.runtime.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
PAIRS_PER_SPLIT = 13
SEED = 7


def main() -> None:
    data = ROOT / "data" / "wallpapers"
    split = split_wallpapers(data, ROOT / "benchmarks" / "validation_images.txt")
    names = [p.relative_to(data).as_posix() for p in split.training]
    atomic_write_text(ROOT / "data" / "train_images.txt", "\n".join(names) + "\n")
    out = ROOT / "results" / "train_val"
    for s in SPLITS:
        er_range = "paper" if s == "er" else "code"
        write_synthetic_set(
            split.validation, out, s, PAIRS_PER_SPLIT, SEED, er_range=er_range, overwrite=True
        )
    print(f"{len(names)} training images; validation pairs in {out}")


if __name__ == "__main__":
    main()
