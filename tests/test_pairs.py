"""Pairs files: exhaustive and sequential pairs, the text format, image-name sources."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from giftcli.io.features_file import features_datasets
from giftcli.io.images import ImageError
from giftcli.io.staged_h5 import StagedH5Writer
from giftcli.matching.pairs import (
    PairsError,
    pairs_exhaustive,
    pairs_sequential,
    read_image_names,
    read_pairs,
    write_pairs,
)
from giftcli.types import Features

NAMES = ["a.png", "b.png", "c.png", "d.png", "e.png"]


def test_exhaustive_is_every_unordered_pair_once():
    pairs = pairs_exhaustive(NAMES)
    assert len(pairs) == 10
    assert {frozenset(p) for p in pairs} == {
        frozenset((a, b)) for a in NAMES for b in NAMES if a < b
    }
    assert all(NAMES.index(a) < NAMES.index(b) for a, b in pairs)
    assert pairs_exhaustive(["only.png"]) == []


def test_sequential_pairs_each_image_with_the_next_n():
    assert pairs_sequential(NAMES, 2) == [
        ("a.png", "b.png"),
        ("a.png", "c.png"),
        ("b.png", "c.png"),
        ("b.png", "d.png"),
        ("c.png", "d.png"),
        ("c.png", "e.png"),
        ("d.png", "e.png"),
    ]
    assert pairs_sequential(NAMES, 10) == pairs_exhaustive(NAMES)
    with pytest.raises(ValueError, match="overlap"):
        pairs_sequential(NAMES, 0)


def test_write_read_round_trip_and_format(tmp_path):
    path = tmp_path / "pairs.txt"
    pairs = [("sub/a.jpg", "b.jpg"), ("b.jpg", "sub/a.jpg"), ("c.jpg", "c.jpg"), ("b.jpg", "c.jpg")]
    write_pairs(path, pairs)
    # One space, one pair per line; the reversed duplicate and the self-pair are gone.
    assert path.read_text() == "sub/a.jpg b.jpg\nb.jpg c.jpg\n"
    assert read_pairs(path) == [("sub/a.jpg", "b.jpg"), ("b.jpg", "c.jpg")]


def test_read_skips_comments_and_blank_lines(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("# made by hand\n\n  a.png   b.png  \nb.png c.png\n# end\n")
    assert read_pairs(path) == [("a.png", "b.png"), ("b.png", "c.png")]


def test_bad_lines_name_the_file_and_line(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("a.png b.png\na.png b.png c.png\n")
    with pytest.raises(PairsError, match=r"pairs\.txt:2: expected 'name0 name1', got 3"):
        read_pairs(path)
    path.write_text("# nothing\n")
    with pytest.raises(PairsError, match="no pairs"):
        read_pairs(path)


def test_names_with_spaces_are_refused_and_nothing_written(tmp_path):
    path = tmp_path / "pairs.txt"
    with pytest.raises(PairsError, match="whitespace"):
        write_pairs(path, [("my photo.jpg", "b.jpg")])
    assert not path.exists()


def test_image_names_from_folder_features_file_and_list(tmp_path):
    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    for name in ("b.png", "a.png", "sub/c.png"):
        cv2.imwrite(str(images / name), np.zeros((8, 8, 3), np.uint8))
    (images / "notes.txt").write_text("not an image")
    assert read_image_names(images) == ["a.png", "b.png", "sub/c.png"]

    features = tmp_path / "features.h5"
    writer = StagedH5Writer(features, {"descriptor": "sift"})
    for name in ("sub/c.png", "a.png"):
        writer.put(
            name, features_datasets(Features(np.zeros((1, 2)), np.zeros((1, 4)), [1.0], (8, 8)))
        )
    writer.close()
    assert read_image_names(features) == ["a.png", "sub/c.png"]  # nested name kept whole

    listing = tmp_path / "list.txt"
    listing.write_text("# video order\nz.png\na.png\n\nm.png\n")
    assert read_image_names(listing) == ["z.png", "a.png", "m.png"]
    listing.write_text("a.png\nb.png\na.png\n")
    with pytest.raises(ImageError, match="listed twice: a.png"):
        read_image_names(listing)
    listing.write_text("\n# empty\n")
    with pytest.raises(PairsError, match="no image names"):
        read_image_names(listing)
