"""Pair sets on disk: HPatches and pair-folder layouts, resizing, synthetic writers."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import blob_image, centroid_near, make_texture, write_image

from giftcli.data.homography_pairs import (
    PairSetError,
    adjust_homography,
    format_homography,
    load_pairs,
    read_pair,
    write_pair_variants,
    write_synthetic_set,
)
from giftcli.data.synthetic_views import project_points, scale_homography, warp_homography
from giftcli.io.images import read_image

FULL = (800, 600)  # HPatches-like size, resized to 480x360 on reading
BLOBS = np.stack(np.meshgrid(np.arange(150, 651, 100), np.arange(150, 451, 100)), -1).reshape(-1, 2)
BLOBS = BLOBS + np.linspace(-0.4, 0.4, len(BLOBS))[:, None]  # sub-pixel positions


def homographies() -> dict[int, np.ndarray]:
    """Known ground truths 1 -> k: a shift, a zoom, a rotation-with-perspective."""
    rot = cv2.getRotationMatrix2D((399.5, 299.5), 12, 1.0)
    H4 = np.vstack([rot, [0, 0, 1]]) @ np.array([[1, 0, 0], [0, 1, 0], [2e-5, -1e-5, 1]])
    return {
        2: np.array([[1, 0, 7.3], [0, 1, -4.1], [0, 0, 1]]),
        3: scale_homography(1.2, FULL),
        4: H4,
    }


def make_hpatches(root: Path, sequences=("i_lamp", "v_wall")) -> Path:
    """Sequences whose image k is image 1 (blobs) warped by H_1_k, at 800x600."""
    image1 = blob_image(BLOBS, FULL, sigma=4.0)
    for seq in sequences:
        write_image(root / seq / "1.ppm", image1)
        for k, H in homographies().items():
            write_image(root / seq / f"{k}.ppm", warp_homography(image1, H, FULL))
            (root / seq / f"H_1_{k}").write_text(format_homography(H))
    return root


def test_hpatches_layout_splits_and_names(tmp_path: Path) -> None:
    pairs = load_pairs(make_hpatches(tmp_path / "hpatches"))
    assert [p.name for p in pairs] == [
        f"{s}/1-{k}" for s in ("i_lamp", "v_wall") for k in (2, 3, 4)
    ]
    assert [p.split for p in pairs] == ["illum"] * 3 + ["view"] * 3
    np.testing.assert_allclose(pairs[0].H_0to1, homographies()[2])
    assert pairs[1].image0.name == "1.ppm" and pairs[1].image1.name == "3.ppm"


@pytest.mark.parametrize("k", [2, 3, 4])
def test_resized_pair_keeps_ground_truth_exact(tmp_path: Path, k: int) -> None:
    """After resizing to max side 480, the adjusted H still maps blob to blob."""
    pairs = load_pairs(make_hpatches(tmp_path / "hp", ("v_x",)))
    pair = next(p for p in pairs if p.name == f"v_x/1-{k}")
    image0, image1, H = read_pair(pair, max_side=480)
    assert image0.shape == image1.shape == (360, 480, 3)
    s = 480 / 800
    blobs0 = (BLOBS + 0.5) * s - 0.5  # blob centres in the resized image 0
    for p0 in blobs0:
        p1 = project_points(H, p0)[0]
        np.testing.assert_allclose(centroid_near(image0, p0, 7), p0, atol=0.1)
        np.testing.assert_allclose(centroid_near(image1, p1, 7), p1, atol=0.15)


def test_adjust_homography_is_identity_for_unit_scale() -> None:
    H = homographies()[4]
    np.testing.assert_allclose(adjust_homography(H, np.ones(2), np.ones(2)), H)


def test_pair_folder_layout_and_split_names(tmp_path: Path) -> None:
    image = make_texture(120, 160, seed=0)
    for folder in (tmp_path / "mine" / "a", tmp_path / "mine" / "b"):
        write_image(folder / "1.png", image)
        write_image(folder / "2.png", image)
        (folder / "H_1_2").write_text(format_homography(np.eye(3)))
    flat = load_pairs(tmp_path / "mine")
    assert [(p.name, p.split) for p in flat] == [("a/1-2", "mine"), ("b/1-2", "mine")]
    nested = load_pairs(tmp_path)
    assert [(p.name, p.split) for p in nested] == [("mine/a/1-2", "mine"), ("mine/b/1-2", "mine")]
    single = load_pairs(tmp_path / "mine" / "a")
    assert [(p.name, p.split) for p in single] == [("a/1-2", "a")]


def test_broken_sets_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(PairSetError, match="not a directory"):
        load_pairs(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PairSetError, match="no image pairs found"):
        load_pairs(tmp_path / "empty")
    seq = tmp_path / "set" / "v_x"
    write_image(seq / "1.png", make_texture(60, 80))
    (seq / "H_1_2").write_text(format_homography(np.eye(3)))
    with pytest.raises(PairSetError, match=r"v_x: no image 2\.\*"):
        load_pairs(tmp_path / "set")
    write_image(seq / "2.png", make_texture(60, 80))
    (seq / "H_1_2").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(
        PairSetError, match=r"H_1_2: expected a 3x3 homography \(9 numbers\), got 6"
    ):
        load_pairs(tmp_path / "set")
    (seq / "H_1_2").write_text("1 0 0\n0 1 0\nzero 0 1\n")
    with pytest.raises(PairSetError, match="H_1_2: not a homography file"):
        load_pairs(tmp_path / "set")
    (seq / "H_1_2").write_text("1 0 0\n2 0 0\n0 0 1\n")
    with pytest.raises(PairSetError, match="H_1_2: singular homography"):
        load_pairs(tmp_path / "set")


@pytest.fixture
def source_images(tmp_path: Path) -> list[Path]:
    paths = []
    for i in range(3):
        paths.append(tmp_path / "src" / f"img{i}.png")
        write_image(paths[-1], make_texture(300, 400, seed=10 + i))
    return paths


def test_write_synthetic_set_round_trip(tmp_path: Path, source_images: list[Path]) -> None:
    out = tmp_path / "set"
    written = write_synthetic_set(source_images, out, "er", 4, seed=3, size=(160, 120))
    loaded = load_pairs(out)
    assert [p.name for p in loaded] == [f"er/{i:04d}/1-2" for i in range(4)]
    assert [p.name for p in written] == [p.name for p in loaded]
    assert {p.split for p in loaded} == {"er"}
    for a, b in zip(written, loaded, strict=True):
        np.testing.assert_array_equal(a.H_0to1, b.H_0to1)  # full float64 precision on disk
        assert read_image(b.image0).shape == read_image(b.image1).shape == (120, 160, 3)
    info = json.loads((out / "er" / "info.json").read_text())
    assert info["seed"] == 3 and info["split"] == "er" and info["er_range"] == "code"
    assert info["pairs"]["0001"]["source"].endswith("img1.png")
    assert info["pairs"]["0001"]["background"] != info["pairs"]["0001"]["source"]
    assert sorted(p.name for p in out.iterdir()) == ["er"]  # no temporary folder left


def test_write_synthetic_set_is_seeded_and_refuses_to_clobber(
    tmp_path: Path, source_images: list[Path]
) -> None:
    a = write_synthetic_set(source_images, tmp_path / "a", "view", 2, seed=1, size=(160, 120))
    b = write_synthetic_set(source_images, tmp_path / "b", "view", 2, seed=1, size=(160, 120))
    c = write_synthetic_set(source_images, tmp_path / "c", "view", 2, seed=2, size=(160, 120))
    assert a[1].image1.read_bytes() == b[1].image1.read_bytes()
    assert a[1].image1.read_bytes() != c[1].image1.read_bytes()
    with pytest.raises(PairSetError, match="already exists"):
        write_synthetic_set(source_images, tmp_path / "a", "view", 2, seed=1, size=(160, 120))
    again = write_synthetic_set(
        source_images, tmp_path / "a", "view", 3, seed=2, size=(160, 120), overwrite=True
    )
    assert len(load_pairs(tmp_path / "a")) == 3
    assert again[0].image1.read_bytes() == c[0].image1.read_bytes()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["view"]
    with pytest.raises(ValueError, match="unknown split"):
        write_synthetic_set(source_images, tmp_path / "d", "blur", 1, seed=0)
    with pytest.raises(PairSetError, match="no source images"):
        write_synthetic_set([], tmp_path / "d", "er", 1, seed=0)


def test_written_pairs_keep_their_ground_truth(tmp_path: Path) -> None:
    """Blobs of image 0 sit where the written H_1_2 sends them in image 1."""
    src = tmp_path / "blobs.png"
    points = np.stack(np.meshgrid(np.arange(60, 421, 60), np.arange(60, 301, 60)), -1)
    write_image(src, blob_image(points.reshape(-1, 2) + 0.3, sigma=3.0))
    pairs = write_synthetic_set([src], tmp_path / "set", "er", 3, seed=0)
    for pair in load_pairs(tmp_path / "set"):
        image0, image1, H = read_pair(pair)
        # random crops move the blobs: find them in image 0 by their peaks
        gray = image0[..., 0]
        peaks = np.argwhere((gray == cv2.dilate(gray, np.ones((9, 9)))) & (gray > 120))
        assert len(peaks) >= 10
        checked = 0
        for y, x in peaks:
            p0 = centroid_near(image0, np.array([x, y]), 12)
            p1 = project_points(H, p0)[0]
            if np.all((p1 > 14) & (p1 < [465, 345])) and np.all((p0 > 14) & (p0 < [465, 345])):
                np.testing.assert_allclose(centroid_near(image1, p1, 12), p1, atol=0.2)
                checked += 1
        assert checked >= 5
    assert len(pairs) == 3


def test_pair_variants_compose_with_the_base_homography(tmp_path: Path) -> None:
    base = load_pairs(make_hpatches(tmp_path / "hp", ("v_x",)))
    written = write_pair_variants(base, tmp_path / "out", "er", seed=5)
    assert [p.split for p in written] == ["er"] * 3
    info = json.loads((tmp_path / "out" / "er" / "info.json").read_text())
    assert [r["base_pair"] for r in info["pairs"].values()] == [p.name for p in base]
    s = 480 / 800
    for pair in written:
        image0, image1, H = read_pair(pair)
        for p0 in (BLOBS + 0.5) * s - 0.5:
            p1 = project_points(H, p0)[0]
            if np.all((p1 > 10) & (p1 < [469, 349])):
                np.testing.assert_allclose(centroid_near(image1, p1, 7), p1, atol=0.3)
