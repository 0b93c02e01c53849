"""The training and validation images: Debian's wallpaper packages (``make data``).

The packages ship the same wallpaper several times: at several resolutions (KDE's
``Name/contents/images/WxH.jpg``, many of them symlinks; MATE's ``Elephants_3840x2160``),
as light and dark variants (GNOME's ``adwaita-l``/``adwaita-d``, KDE's ``images_dark``),
as ``screenshot.*`` previews, and as colour variants of one design (MATE's
``Ubuntu-Mate-{Cold,Warm,...}-no-logo``). So images are grouped, and a held-out
wallpaper takes its whole group out of training:

- by name: the KDE package folder, else the file stem, lower-cased, without
  ``WxH`` resolution tokens and light/dark suffixes (``-d``, ``-l``, ``-dark``, ...);
- by content: images whose coarse gray layout (:func:`image_fingerprint`) correlates
  above :data:`NEAR_DUPLICATE_CORRELATION` are merged (resolutions, recolourings).

Skipped: symlinks to an image already listed, ``screenshot.*`` previews, test fixtures
(any file under a ``tests/`` folder), images with a
side under :data:`MIN_SIDE` px, unreadable files; svg is not an image format here.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from ..io.images import ImageError, list_images, read_image, to_gray
from ..runtime.progress import progress_bar

logger = logging.getLogger("giftcli")

MIN_SIDE = 480
"""Images whose shorter side is below this many px are skipped (previews, icons)."""
NEAR_DUPLICATE_CORRELATION = 0.97
"""Fingerprint correlation above which two images count as the same wallpaper.

On the Debian packages, resolution copies and recolourings correlate above 0.99 and
the most similar unrelated pair (two dark gradients) at 0.91."""
FINGERPRINT_SIZE = 16
_RESOLUTION = re.compile(r"[-_ ]?\d{3,5}x\d{3,5}")
_VARIANT = re.compile(r"[-_ ](d|l|dark|light|day|night)$")


@dataclass(frozen=True)
class Wallpaper:
    """One usable image: its name (posix, relative to the root) and near-duplicate group."""

    name: str
    group: str
    size: tuple[int, int]  # (W, H)


@dataclass
class WallpaperSplit:
    """Training and validation image paths; a validation image's group is never trained on."""

    training: list[Path]
    validation: list[Path]
    held_out: dict[str, list[str]] = field(default_factory=dict)  # group -> its names


def name_key(name: str) -> str:
    """The name part of a wallpaper's group (``wallpapers/Flow/contents/...`` -> ``flow``)."""
    parts = PurePosixPath(name).parts
    if "contents" in parts[1:]:
        base = parts[parts.index("contents") - 1]
    else:
        base = PurePosixPath(name).stem
    key = _RESOLUTION.sub("", base.lower())
    while _VARIANT.search(key):
        key = _VARIANT.sub("", key)
    return key


def image_fingerprint(image: np.ndarray) -> np.ndarray:
    """A (256,) unit vector of the zero-mean 16x16 gray thumbnail (zeros for a flat image)."""
    size = (FINGERPRINT_SIZE, FINGERPRINT_SIZE)
    thumb = cv2.resize(to_gray(image), size, interpolation=cv2.INTER_AREA).astype(np.float64)
    thumb = thumb.ravel() - thumb.mean()
    norm = np.linalg.norm(thumb)
    return thumb / norm if norm > 1e-6 else thumb


def _is_preview(name: str) -> bool:
    """A ``screenshot.*`` preview, or a fixture of a package's test suite (``tests/``)."""
    path = PurePosixPath(name)
    return path.stem.lower() == "screenshot" or "tests" in path.parts[:-1]


def scan_wallpapers(root: Path, progress: bool = False) -> list[Wallpaper]:
    """Every usable image under ``root`` with its near-duplicate group, sorted by name.

    Reads each image once (about 8 s for the four Debian packages on 2 cores).

    Raises:
        ImageError: ``root`` is not a directory.
    """
    root = Path(root)
    names = [n for n in list_images(root) if not _is_preview(n)]
    names.sort(key=lambda n: (root / n).is_symlink())  # stable: files before their aliases
    seen: set[Path] = set()
    candidates = []
    for name in names:
        real = (root / name).resolve()
        if real not in seen:
            seen.add(real)
            candidates.append(name)
    kept_names, sizes, prints = [], [], []
    with progress_bar(candidates, "scan wallpapers", progress) as bar:
        for name in bar:
            try:
                image = read_image(root / name)
            except ImageError as e:
                logger.warning("skipping %s", e)
                continue
            h, w = image.shape[:2]
            if min(h, w) < MIN_SIDE:
                continue
            kept_names.append(name)
            sizes.append((w, h))
            prints.append(image_fingerprint(image))
    parent = list(range(len(kept_names)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(i: int, j: int) -> None:
        parent[find(i)] = find(j)

    first_with_key: dict[str, int] = {}
    for i, name in enumerate(kept_names):
        union(i, first_with_key.setdefault(name_key(name), i))
    if prints:
        similar = np.stack(prints) @ np.stack(prints).T
        for i, j in zip(*np.nonzero(np.triu(similar > NEAR_DUPLICATE_CORRELATION, 1)), strict=True):
            union(int(i), int(j))
    members: dict[int, list[int]] = {}
    for i in range(len(kept_names)):
        members.setdefault(find(i), []).append(i)
    group_of = {}
    for idx in members.values():
        label = min(name_key(kept_names[i]) for i in idx)
        group_of.update({i: label for i in idx})
    return sorted(
        (Wallpaper(n, group_of[i], sizes[i]) for i, n in enumerate(kept_names)),
        key=lambda wp: wp.name,
    )


def split_wallpapers(root: Path, validation_list: Path, progress: bool = False) -> WallpaperSplit:
    """Training images (every group without a listed image) and the listed validation ones.

    Args:
        root: the unpacked packages (``data/wallpapers``).
        validation_list: names relative to ``root``, one per line, ``#`` comments allowed
            (``benchmarks/validation_images.txt``).

    Raises:
        ImageError: ``root`` is missing, or a listed image is missing or not usable
            (a preview, an alias, too small or unreadable).
    """
    root = Path(root)
    listed = list_images(root, validation_list)
    wallpapers = scan_wallpapers(root, progress)
    by_name = {wp.name: wp for wp in wallpapers}
    unusable = [n for n in listed if n not in by_name]
    if unusable:
        raise ImageError(
            f"{validation_list}: listed image(s) skipped as preview, alias, under "
            f"{MIN_SIDE} px or unreadable: " + ", ".join(unusable)
        )
    held = {by_name[n].group for n in listed}
    return WallpaperSplit(
        training=[root / wp.name for wp in wallpapers if wp.group not in held],
        validation=[root / n for n in listed],
        held_out={g: [wp.name for wp in wallpapers if wp.group == g] for g in sorted(held)},
    )
