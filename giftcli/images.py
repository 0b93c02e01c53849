"""Finding and reading images, with clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

IMAGE_EXTENSIONS = (
    ".jpg",
    ".jpeg",
    ".png",
    ".ppm",
    ".pgm",
    ".bmp",
    ".tif",
    ".tiff",
    ".webp",
)
MAX_PIXELS = 100_000_000
"""Images above this many pixels are refused (decompression-bomb guard)."""


class ImageError(ValueError):
    """An image file that cannot be used; the message names the file."""


def read_name_list(path: Path) -> list[str]:
    """The names listed in a text file: one per line, blank lines and ``#`` comments skipped."""
    lines = Path(path).read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


def list_images(root: Path, image_list: Path | None = None) -> list[str]:
    """Image names (posix paths relative to ``root``), sorted.

    Found recursively by extension (case-insensitive), or read from ``image_list``
    (one name per line, ``#`` comments allowed).
    """
    root = Path(root)
    if not root.is_dir():
        raise ImageError(f"{root}: not a directory")
    if image_list is not None:
        names = read_name_list(image_list)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise ImageError(
                f"{image_list}: {len(missing)} listed image(s) not under {root}: "
                + ", ".join(missing[:5])
            )
        return names
    return sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )


def _header_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PNG or JPEG header without decoding pixels, when recognisable."""
    with open(path, "rb") as f:
        head = f.read(32)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if head[:2] != b"\xff\xd8":
            return None
        f.seek(2)
        while True:
            marker = f.read(4)
            if len(marker) < 4 or marker[0] != 0xFF:
                return None
            length = int.from_bytes(marker[2:4], "big")
            if marker[1] in (
                0xC0,
                0xC1,
                0xC2,
                0xC3,
                0xC5,
                0xC6,
                0xC7,
                0xC9,
                0xCA,
                0xCB,
            ):
                seg = f.read(5)
                return int.from_bytes(seg[3:5], "big"), int.from_bytes(seg[1:3], "big")
            f.seek(length - 2, 1)


def read_image(path: Path) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB.

    Gray images are replicated to 3 channels, alpha is dropped, 16-bit images are
    scaled to 8 bits.

    Raises:
        ImageError: missing, unreadable, truncated or absurdly large file.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such file")
    try:
        size = _header_size(path)
        data = np.fromfile(path, np.uint8)
    except OSError as e:  # e.g. no read permission: this image fails, not the run
        raise ImageError(f"{path}: cannot read ({e.strerror or e})") from e
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise ImageError(
            f"{path}: {size[0]}x{size[1]} pixels exceeds the {MAX_PIXELS:,} pixel limit"
        )
    if data[:2].tobytes() == b"\xff\xd8" and b"\xff\xd9" not in data[-4096:].tobytes():
        # libjpeg decodes a truncated file with a warning and gray fill: refuse it.
        raise ImageError(f"{path}: truncated JPEG (no end-of-image marker)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{path}: not a readable image (unknown format or truncated)")
    if img.shape[0] * img.shape[1] > MAX_PIXELS:
        raise ImageError(f"{path}: {img.shape[1]}x{img.shape[0]} pixels exceeds the limit")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"{path}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_max(image: np.ndarray, max_side: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Downscale so that the longer side is at most ``max_side`` (never upscale).

    Returns:
        ``(image, scale)`` with ``scale = (new_w / w, new_h / h)``. Keypoints found
        in the resized image map back as ``(kp + 0.5) / scale - 0.5``.
    """
    h, w = image.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return image, np.ones(2)
    ratio = max_side / max(h, w)
    size = (max(1, round(w * ratio)), max(1, round(h * ratio)))
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return resized, np.array([size[0] / w, size[1] / h])


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB uint8 -> (H, W) gray uint8."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
