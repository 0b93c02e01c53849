"""Image pairs files (hloc / COLMAP format): making, writing and parsing them.

One ``name0 name1`` per line, separated by a single space (COLMAP splits on one
space, so names with whitespace are refused), ``#`` lines are comments. Pairs are
unordered: a file never holds both (a, b) and (b, a), nor (a, a).
"""

from __future__ import annotations

from pathlib import Path

import h5py

from ..io.h5_reading import list_h5_names
from ..io.images import list_images, read_image_list
from ..io.text_lists import name_problem, read_lines
from ..runtime.atomic import atomic_write_text
from ..runtime.errors import GiftError
from ..types import Pair


class PairsError(GiftError, ValueError):
    """A pairs file or image list that cannot be used; the message names the file and line."""


def pairs_exhaustive(names: list[str]) -> list[Pair]:
    """Every unordered pair ``(names[i], names[j])`` with ``i < j``."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def pairs_sequential(names: list[str], overlap: int) -> list[Pair]:
    """Each image with the next ``overlap`` images in order (video sequences).

    Raises:
        ValueError: ``overlap`` < 1.
    """
    if overlap < 1:
        raise ValueError(f"sequential overlap must be >= 1, got {overlap}")
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 1 + overlap]]


def read_image_names(source: Path) -> list[str]:
    """Image names from a folder of images, a features file (HDF5) or a text image list.

    A folder is searched recursively (names relative to it, sorted); an HDF5 file
    gives its image groups; a text file gives one name per line in file order
    (:func:`giftcli.io.images.read_image_list`).

    Raises:
        PairsError: no names found, or a ``.h5`` file that is not HDF5.
        ImageError: an unusable list (not text, names twice or outside the folder).
        H5FileError: an unreadable HDF5 file.
    """
    source = Path(source)
    if source.is_dir():
        names = list_images(source)
    elif h5py.is_hdf5(source):
        names = list_h5_names(source)
    elif source.suffix.lower() in (".h5", ".hdf5"):
        raise PairsError(f"{source}: not an HDF5 file (a features file was expected)")
    else:
        names = read_image_list(source)
    if not names:
        raise PairsError(f"{source}: no image names found")
    return names


def _check_names(pairs: list[Pair], where: str) -> None:
    for n0, n1 in pairs:
        for n in (n0, n1):
            problem = name_problem(n)
            if problem:
                raise PairsError(f"{where}: image name {n!r}: {problem}")


def dedup_pairs(pairs: list[Pair]) -> list[Pair]:
    """Drop self-pairs and repeats of an unordered pair (first occurrence kept)."""
    seen: set[frozenset[str]] = set()
    out = []
    for n0, n1 in pairs:
        key = frozenset((n0, n1))
        if n0 == n1 or key in seen:
            continue
        seen.add(key)
        out.append((n0, n1))
    return out


def write_pairs(path: Path, pairs: list[Pair]) -> None:
    """Write a pairs file atomically (duplicates and self-pairs removed).

    Raises:
        PairsError: an image name is empty or contains whitespace.
    """
    _check_names(pairs, str(path))
    atomic_write_text(Path(path), "".join(f"{a} {b}\n" for a, b in dedup_pairs(pairs)))


def read_pairs(path: Path) -> list[Pair]:
    """Parse a pairs file (see module doc); repeats and self-pairs are dropped.

    Raises:
        PairsError: a line that is not two names (file and line number in the message),
            or a file without any pair of two different images.
    """
    pairs = []
    for number, line in read_lines(path, "pairs file", PairsError):
        fields = line.split()
        if len(fields) != 2:
            raise PairsError(
                f"{path}:{number}: expected 'name0 name1', got {len(fields)} field(s): {line!r}"
            )
        pairs.append((fields[0], fields[1]))
    if not pairs:
        raise PairsError(f"{path}: no pairs in the file")
    pairs = dedup_pairs(pairs)
    if not pairs:
        raise PairsError(f"{path}: only self-pairs (an image with itself): nothing to match")
    return pairs


def make_pairs(
    source: Path,
    output: Path,
    *,
    sequential: int | None = None,
    retrieval: int | None = None,
) -> list[Pair]:
    """Write the pairs file of ``gift pairs``: every pair of the images of ``source``; or
    each image with the next ``sequential`` ones (video), and/or with its ``retrieval``
    most similar images (:func:`giftcli.matching.retrieval.pairs_retrieval`; the
    sequential pairs first); returns the pairs written.

    Args:
        source: a folder of images, a features file or a text list of image names
            (:func:`read_image_names`; its order is the order ``sequential`` follows);
            a features file for ``retrieval``.

    Raises:
        PairsError, ImageError, H5FileError, RetrievalError: an unusable source, or
            names a pairs file cannot hold.
    """
    names = read_image_names(source)
    if not sequential and not retrieval:
        pairs = pairs_exhaustive(names)
    else:
        pairs = pairs_sequential(names, sequential) if sequential else []
        if retrieval:
            if not h5py.is_hdf5(source):
                raise PairsError(
                    f"{source}: retrieval needs a features file (gift extract -o), "
                    "not a folder or a list of images"
                )
            from .retrieval import pairs_retrieval  # torch, for this option only

            pairs += pairs_retrieval(source, retrieval, names)
    write_pairs(output, pairs)
    return dedup_pairs(pairs)
