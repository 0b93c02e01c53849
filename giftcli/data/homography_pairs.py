"""Sets of image pairs with ground-truth homographies, on disk.

One layout covers HPatches and our own sets: a *sequence folder* holds ``1.<ext>``,
further images ``k.<ext>`` and, for each, a text file ``H_1_k`` with the 3x3 homography
from image 1 to image k (pixel coordinates). HPatches sequences (``1.ppm .. 6.ppm``,
``H_1_2 .. H_1_6``) give pairs 1-2 .. 1-6; a pair folder ``1.png 2.png H_1_2`` gives one.

The split of a sequence is ``illum`` for HPatches ``i_*`` folders and ``view`` for
``v_*``; otherwise the first folder below the set root (``OUT/er/0007`` is in ``er``),
or the root's own name for sequences directly under it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..io.images import IMAGE_EXTENSIONS, encode_png, read_image, resize_max
from ..runtime.atomic import prepare_output
from ..runtime.errors import GiftError
from ..runtime.progress import progress_bar
from .synthetic_views import SPLITS, SYNTHETIC_SIZE, crop_to_size, synthesize_view

HPATCHES_MAX_SIDE = 480
"""The authors resize HPatches so that the longer side is 480 px."""
_H_FILE = re.compile(r"H_1_(\d+)")


class PairSetError(GiftError, ValueError):
    """A pair set that cannot be used; the message names the file or folder."""


@dataclass
class HomographyPair:
    """Two images and the homography that maps image-0 pixels to image-1 pixels."""

    name: str
    split: str
    image0: Path
    image1: Path
    H_0to1: np.ndarray  # (3, 3) float64, at the files' own resolution


def read_homography(path: Path) -> np.ndarray:
    """Read a 3x3 homography written as 9 whitespace-separated numbers.

    Raises:
        PairSetError: not 9 finite numbers, or a singular matrix.
    """
    try:
        values = [float(v) for v in Path(path).read_text().split()]
    except ValueError as e:
        raise PairSetError(f"{path}: not a homography file ({e})") from e
    if len(values) != 9 or not np.all(np.isfinite(values)):
        raise PairSetError(f"{path}: expected a 3x3 homography (9 numbers), got {len(values)}")
    H = np.array(values, np.float64).reshape(3, 3)
    if abs(np.linalg.det(H)) < 1e-12:
        raise PairSetError(f"{path}: singular homography")
    return H


def format_homography(H: np.ndarray) -> str:
    """The text of an ``H_1_k`` file (full float64 precision)."""
    return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.asarray(H)) + "\n"


def _find_image(folder: Path, stem: str) -> Path:
    found = [p for p in folder.iterdir() if p.stem == stem and p.suffix.lower() in IMAGE_EXTENSIONS]
    if not found:
        raise PairSetError(f"{folder}: no image {stem}.* beside H_1_{stem}")
    if len(found) > 1:
        raise PairSetError(f"{folder}: several images named {stem}.*: {sorted(found)}")
    return found[0]


def _split_of(folder: Path, root: Path) -> str:
    if folder.name.startswith("i_"):
        return "illum"
    if folder.name.startswith("v_"):
        return "view"
    rel = folder.relative_to(root).parts
    return rel[0] if len(rel) > 1 else root.resolve().name


def load_pairs(root: Path) -> list[HomographyPair]:
    """All pairs under ``root`` (HPatches or pair-folder layout), sorted by name.

    Raises:
        PairSetError: ``root`` is not a folder, holds no pairs, or a sequence is broken
            (missing image, malformed ``H_1_k``).
    """
    root = Path(root)
    if not root.is_dir():
        raise PairSetError(f"{root}: not a directory")
    folders = sorted({p.parent for p in root.rglob("H_1_*") if _H_FILE.fullmatch(p.name)})
    pairs = []
    for folder in folders:
        seq = folder.relative_to(root).as_posix()
        seq = root.resolve().name if seq == "." else seq
        image0 = _find_image(folder, "1")
        split = _split_of(folder, root)
        for h_file in sorted(folder.glob("H_1_*"), key=lambda p: p.name):
            match = _H_FILE.fullmatch(h_file.name)
            if match is None:
                continue
            k = match.group(1)
            pairs.append(
                HomographyPair(
                    f"{seq}/1-{k}", split, image0, _find_image(folder, k), read_homography(h_file)
                )
            )
    if not pairs:
        raise PairSetError(
            f"{root}: no image pairs found (expected folders with 1.png 2.png H_1_2, "
            "or HPatches sequences 1.ppm .. 6.ppm H_1_2 .. H_1_6)"
        )
    return sorted(pairs, key=lambda p: p.name)


def adjust_homography(H_0to1: np.ndarray, scale0: np.ndarray, scale1: np.ndarray) -> np.ndarray:
    """``H_0to1`` for the images resized by ``(sx, sy)`` factors ``scale0`` and ``scale1``.

    Uses the pixel-centre resize map ``x' = (x + 0.5) * s - 0.5`` (the authors' code uses
    ``diag(s, s, 1)``, which differs by under half a pixel).
    """

    def resize_map(scale: np.ndarray) -> np.ndarray:
        sx, sy = scale
        return np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]])

    return resize_map(scale1) @ np.asarray(H_0to1, np.float64) @ np.linalg.inv(resize_map(scale0))


def read_pair(
    pair: HomographyPair, max_side: int | None = HPATCHES_MAX_SIDE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both images (RGB uint8), downscaled to ``max_side``, and their adjusted ``H_0to1``."""
    image0, scale0 = resize_max(read_image(pair.image0), max_side)
    image1, scale1 = resize_max(read_image(pair.image1), max_side)
    return image0, image1, adjust_homography(pair.H_0to1, scale0, scale1)


def _write_split(
    out: Path,
    split: str,
    items: Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, dict]],
    info: dict,
    overwrite: bool,
) -> list[HomographyPair]:
    """Write pair folders ``out/split/NNNN`` into a temporary folder, then move it in place."""
    final = Path(out) / split
    if final.exists() and not overwrite:
        raise PairSetError(f"{final}: already exists; pass overwrite (--overwrite) to replace it")
    prepare_output(final)
    tmp = final.with_name(f".{split}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        records = {}
        for i, (image0, image1, H, record) in enumerate(items):
            folder = tmp / f"{i:04d}"
            folder.mkdir()
            (folder / "1.png").write_bytes(encode_png(image0))
            (folder / "2.png").write_bytes(encode_png(image1))
            (folder / "H_1_2").write_text(format_homography(H))
            records[folder.name] = record
        info = {**info, "gift_version": __version__, "split": split, "pairs": records}
        (tmp / "info.json").write_text(json.dumps(info, indent=2) + "\n")
        if final.exists():
            old = final.with_name(f".{split}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return [p for p in load_pairs(out) if p.split == split]


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {list(SPLITS)}")


def write_synthetic_set(
    image_paths: list[Path],
    out: Path,
    split: str,
    num_pairs: int,
    seed: int,
    *,
    size: tuple[int, int] = SYNTHETIC_SIZE,
    er_range: str = "code",
    overwrite: bool = False,
    progress: bool = False,
) -> list[HomographyPair]:
    """Write ``num_pairs`` seeded pairs of one split into ``out/split/NNNN/``.

    Pair i crops image ``i % len(image_paths)`` at random to ``size`` (image 0) and
    makes its second view with :func:`giftcli.data.synthetic_views.synthesize_view`; the
    uncovered area is filled from a random crop of another image. Pair i depends only
    on ``(seed, split, i)`` and the images, so a longer set extends a shorter one.
    ``out/split/info.json`` records the settings and each pair's source images.

    Raises:
        PairSetError: no images, or ``out/split`` exists and ``overwrite`` is false.
        ImageError: an image cannot be read.
    """
    _check_split(split)
    image_paths = [Path(p) for p in image_paths]
    if not image_paths:
        raise PairSetError(f"{out}: no source images to make the {split!r} split from")
    # sources are kept in memory at twice the output size: enough for any crop
    sources: dict[int, np.ndarray] = {}

    def source(k: int) -> np.ndarray:
        if k not in sources:
            sources[k] = resize_max(read_image(image_paths[k]), 2 * max(size))[0]
        return sources[k]

    def items() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, dict]]:
        n = len(image_paths)
        with progress_bar(range(num_pairs), f"make {split}", progress) as bar:
            for i in bar:
                rng = np.random.default_rng([seed, SPLITS.index(split), i])
                k = i % n
                image0 = crop_to_size(source(k), size, rng)
                record = {"source": str(image_paths[k])}
                background = None
                if n > 1:
                    b = (k + 1 + int(rng.integers(n - 1))) % n
                    background = crop_to_size(source(b), size, rng)
                    record["background"] = str(image_paths[b])
                image1, H = synthesize_view(split, image0, rng, background, er_range)
                yield image0, image1, H, record

    info = {"seed": seed, "size": list(size), "er_range": er_range, "from": "images"}
    return _write_split(out, split, items(), info, overwrite)


def write_pair_variants(
    pairs: list[HomographyPair],
    out: Path,
    split: str,
    seed: int,
    *,
    max_side: int | None = HPATCHES_MAX_SIDE,
    er_range: str = "code",
    overwrite: bool = False,
    progress: bool = False,
) -> list[HomographyPair]:
    """Write one seeded variant of every pair into ``out/split/NNNN/`` (ES/ER-HPatches).

    As the authors built ES- and ER-HPatches: both images are read downscaled to
    ``max_side``, image 1 gets the split's transform ``T`` (background from image 1 of
    another pair) and the new ground truth is ``T @ H_0to1``.

    Raises:
        PairSetError: no pairs, or ``out/split`` exists and ``overwrite`` is false.
    """
    _check_split(split)
    if not pairs:
        raise PairSetError(f"{out}: no pairs to make the {split!r} split from")

    def items() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, dict]]:
        n = len(pairs)
        with progress_bar(range(n), f"make {split}", progress) as bar:
            for i in bar:
                rng = np.random.default_rng([seed, SPLITS.index(split), i])
                image0, image1, H_0to1 = read_pair(pairs[i], max_side)
                record = {"base_pair": pairs[i].name, "base_split": pairs[i].split}
                background = None
                if n > 1:
                    b = (i + 1 + int(rng.integers(n - 1))) % n
                    background = resize_max(read_image(pairs[b].image1), max_side)[0]
                    record["background"] = str(pairs[b].image1)
                image1, T = synthesize_view(split, image1, rng, background, er_range)
                yield image0, image1, T @ H_0to1, record

    info = {"seed": seed, "max_side": max_side, "er_range": er_range, "from": "pairs"}
    return _write_split(out, split, items(), info, overwrite)
