"""Finding and reading images, with clear errors for bad files."""

from __future__ import annotations

from collections import Counter
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from ..runtime.atomic import atomic_write_bytes
from ..runtime.errors import GiftError
from .text_lists import read_lines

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


class ImageError(GiftError, ValueError):
    """An image file (or list of images) that cannot be used; the message names the file."""


def read_name_list(path: Path) -> list[str]:
    """The names listed in a text file, one per line (:mod:`giftcli.io.text_lists`).

    Raises:
        ImageError: the file is not UTF-8 text.
    """
    return [line for _, line in read_lines(path, "list of image names", ImageError)]


def read_image_list(path: Path) -> list[str]:
    """The image names of a list file (:func:`read_name_list`), in order, normalised
    (``./a.png`` is ``a.png``).

    Raises:
        ImageError: a name outside the image folder (absolute, or with ``..``), or a
            name listed twice.
    """
    names = [PurePosixPath(n).as_posix() for n in read_name_list(path)]
    outside = [n for n in names if n.startswith("/") or ".." in PurePosixPath(n).parts]
    if outside:
        raise ImageError(
            f"{path}: names must be relative to the image folder, without '..': "
            + ", ".join(outside[:5])
        )
    twice = sorted(n for n, count in Counter(names).items() if count > 1)
    if twice:
        raise ImageError(f"{path}: image names listed twice: {', '.join(twice[:10])}")
    return names


def list_images(root: Path, image_list: Path | None = None) -> list[str]:
    """Image names (posix paths relative to ``root``).

    Found recursively by extension (case-insensitive), sorted, or read from
    ``image_list`` in its order (:func:`read_image_list`).

    Raises:
        ImageError: ``root`` is not a folder, or the list is unusable or names
            missing files.
    """
    root = Path(root)
    if not root.is_dir():
        raise ImageError(f"{root}: not a directory")
    if image_list is not None:
        names = read_image_list(image_list)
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


_STANDALONE_MARKERS = {0x01, *range(0xD0, 0xD8)}  # TEM and RST0-7: no length field


def _jpeg_complete(data: bytes) -> bool:
    """Whether a JPEG's segments and scans run up to its end-of-image marker.

    Walks the markers, skipping each segment by its length (so an EXIF thumbnail's
    end marker is not taken for the image's) and each scan's entropy-coded data up
    to the next marker. Whatever follows the end marker (a phone's motion-photo
    video, say) is ignored.
    """
    pos, end = 2, len(data)
    while pos + 1 < end:
        if data[pos] != 0xFF:  # stray bytes between segments: libjpeg skips them too
            pos = data.find(b"\xff", pos)
            if pos < 0:
                return False
            continue
        marker = data[pos + 1]
        if marker == 0xD9:
            return True
        if marker == 0xFF or marker in _STANDALONE_MARKERS:  # fill byte, or no length
            pos += 1 if marker == 0xFF else 2
            continue
        if pos + 3 >= end:
            return False
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker == 0xDA:  # start of scan: entropy-coded data up to the next marker
            while True:
                pos = data.find(b"\xff", pos)
                if pos < 0 or pos + 1 >= end:
                    return False
                if data[pos + 1] == 0x00 or data[pos + 1] in _STANDALONE_MARKERS:
                    pos += 2  # a stuffed 0xFF byte, or a restart marker
                elif data[pos + 1] == 0xFF:
                    pos += 1
                else:
                    break
    return False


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
    if data[:2].tobytes() == b"\xff\xd8" and not _jpeg_complete(data.tobytes()):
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
    size = resized_size(w, h, max_side)
    if size == (w, h):
        return image, np.ones(2)
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return resized, np.array([size[0] / w, size[1] / h])


def resized_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """``(W, H)`` of a ``width`` x ``height`` image after :func:`resize_max`."""
    if not max_side or max(width, height) <= max_side:
        return width, height
    ratio = max_side / max(width, height)
    return max(1, round(width * ratio)), max(1, round(height * ratio))


def encode_png(image: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 RGB image as PNG bytes.

    Raises:
        ValueError: OpenCV could not encode it.
    """
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("OpenCV could not encode the picture as PNG")
    return data.tobytes()


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG, atomically."""
    atomic_write_bytes(Path(path), encode_png(image))


def write_jpeg(path: Path, image: np.ndarray, quality: int = 95) -> None:
    """Write an (H, W, 3) uint8 RGB image as JPEG of ``quality``, atomically.

    Raises:
        ValueError: OpenCV could not encode it.
    """
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the picture as JPEG")
    atomic_write_bytes(Path(path), data.tobytes())


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB uint8 -> (H, W) gray uint8."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
