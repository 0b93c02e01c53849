"""Wallpaper training/validation split: a held-out wallpaper never has a twin in training."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import make_texture, write_image

from giftcli.data.wallpapers import (
    NEAR_DUPLICATE_CORRELATION,
    image_fingerprint,
    name_key,
    scan_wallpapers,
    split_wallpapers,
)
from giftcli.io.images import ImageError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A miniature of the Debian wallpaper packages, with every kind of twin."""
    root = tmp_path / "wallpapers"
    alpha, dark, beta = (make_texture(480, 640, seed=s) for s in (1, 2, 3))
    kde = "usr/share/wallpapers"
    write_image(root / f"{kde}/Alpha/contents/images/1280x960.jpg", alpha)
    os.symlink("1280x960.jpg", root / f"{kde}/Alpha/contents/images/640x480.jpg")
    write_image(root / f"{kde}/Alpha/contents/images_dark/1280x960.jpg", dark)
    write_image(root / f"{kde}/Alpha/contents/screenshot.png", cv2.resize(alpha, (400, 300)))
    write_image(root / f"{kde}/Beta/contents/images/1280x960.png", beta)
    gnome = "usr/share/backgrounds/gnome"
    write_image(root / f"{gnome}/gamma-l.png", make_texture(480, 640, seed=4))
    write_image(root / f"{gnome}/gamma-d.png", 255 - make_texture(480, 640, seed=5))
    (root / f"{gnome}/gamma.svg").write_text("<svg/>")
    mate = "usr/share/backgrounds/mate"
    delta = make_texture(480, 640, seed=6)
    write_image(root / f"{mate}/Delta.jpg", delta)
    write_image(root / f"{mate}/Delta_1280x960.jpg", cv2.resize(delta, (1280, 960)))
    aurora = make_texture(480, 640, seed=7)
    write_image(root / f"{mate}/Aurora-Cold-no-logo.png", aurora)
    warm = np.clip(aurora * np.array([1.3, 0.9, 0.6]), 0, 255).astype(np.uint8)
    write_image(root / f"{mate}/Aurora-Warm-no-logo.png", warm)
    write_image(root / f"{mate}/tiny.png", make_texture(200, 300, seed=8))
    write_image(root / "usr/share/backgrounds/omega.jpg", make_texture(480, 640, seed=9))
    fixture = "usr/lib/python3/dist-packages/skimage/registration/tests/data/moved.png"
    write_image(root / fixture, make_texture(480, 640, seed=10))
    return root


def test_name_key() -> None:
    assert name_key("usr/share/wallpapers/Flow/contents/images_dark/720x1440.jpg") == "flow"
    assert name_key("usr/share/backgrounds/gnome/adwaita-d.webp") == "adwaita"
    assert name_key("usr/share/backgrounds/gnome/adwaita-l.webp") == "adwaita"
    assert name_key("usr/share/backgrounds/mate/abstract/Elephants_3840x2160.jpg") == "elephants"
    assert name_key("usr/share/backgrounds/mate/desktop/MATE-Stripes-Dark.png") == "mate-stripes"
    assert name_key("usr/share/backgrounds/mate/nature/Garden.jpg") == "garden"


def test_fingerprint_sees_through_resolution_and_colour_but_not_content() -> None:
    a, b = make_texture(480, 640, seed=1), make_texture(480, 640, seed=2)
    tinted = np.clip(a * np.array([1.3, 0.9, 0.6]), 0, 255).astype(np.uint8)
    fa = image_fingerprint(a)
    assert fa @ image_fingerprint(cv2.resize(a, (1280, 960))) > NEAR_DUPLICATE_CORRELATION
    assert fa @ image_fingerprint(tinted) > NEAR_DUPLICATE_CORRELATION
    assert fa @ image_fingerprint(b) < 0.5
    assert not image_fingerprint(np.full((64, 64, 3), 7, np.uint8)).any()


def test_scan_groups_twins_and_skips_the_rest(tree: Path) -> None:
    wallpapers = scan_wallpapers(tree)
    groups: dict[str, list[str]] = {}
    for wp in wallpapers:
        groups.setdefault(wp.group, []).append(Path(wp.name).name)
    assert groups == {
        "alpha": ["1280x960.jpg", "1280x960.jpg"],  # images/ and images_dark/
        "aurora-cold-no-logo": ["Aurora-Cold-no-logo.png", "Aurora-Warm-no-logo.png"],
        "beta": ["1280x960.png"],
        "delta": ["Delta.jpg", "Delta_1280x960.jpg"],
        "gamma": ["gamma-d.png", "gamma-l.png"],
        "omega": ["omega.jpg"],
    }
    names = {wp.name for wp in wallpapers}
    assert not any(
        n.endswith(("640x480.jpg", "screenshot.png", "tiny.png", ".svg", "moved.png"))
        for n in names
    )


def test_split_holds_out_whole_groups(tree: Path, tmp_path: Path) -> None:
    listed = tmp_path / "validation.txt"
    listed.write_text(
        "# held out\n"
        "usr/share/wallpapers/Alpha/contents/images/1280x960.jpg\n"
        "usr/share/backgrounds/mate/Aurora-Cold-no-logo.png\n"
    )
    split = split_wallpapers(tree, listed)
    assert split.validation == [
        tree / "usr/share/wallpapers/Alpha/contents/images/1280x960.jpg",
        tree / "usr/share/backgrounds/mate/Aurora-Cold-no-logo.png",
    ]
    trained = sorted(p.relative_to(tree).as_posix() for p in split.training)
    assert trained == [
        "usr/share/backgrounds/gnome/gamma-d.png",
        "usr/share/backgrounds/gnome/gamma-l.png",
        "usr/share/backgrounds/mate/Delta.jpg",
        "usr/share/backgrounds/mate/Delta_1280x960.jpg",
        "usr/share/backgrounds/omega.jpg",
        "usr/share/wallpapers/Beta/contents/images/1280x960.png",
    ]
    assert sorted(split.held_out) == ["alpha", "aurora-cold-no-logo"]


def test_validation_list_errors_name_the_problem(tree: Path, tmp_path: Path) -> None:
    listed = tmp_path / "validation.txt"
    listed.write_text("usr/share/backgrounds/missing.jpg\n")
    with pytest.raises(ImageError, match="1 listed image.*missing.jpg"):
        split_wallpapers(tree, listed)
    listed.write_text("usr/share/wallpapers/Alpha/contents/images/640x480.jpg\n")  # an alias
    with pytest.raises(ImageError, match="skipped as preview, alias.*640x480.jpg"):
        split_wallpapers(tree, listed)
    with pytest.raises(ImageError, match="not a directory"):
        split_wallpapers(tmp_path / "nowhere", listed)


@pytest.mark.slow
@pytest.mark.skipif(not (REPO / "data" / "wallpapers").is_dir(), reason="needs `make data`")
def test_committed_validation_list_has_no_twin_in_training() -> None:
    """On the real packages: no training image is, resolves to, or looks like a held-out one."""
    root = REPO / "data" / "wallpapers"
    split = split_wallpapers(root, REPO / "benchmarks" / "validation_images.txt")
    assert 12 <= len(split.validation) <= 16
    from giftcli.io.images import read_image

    held = {p.resolve() for p in split.validation}
    val_keys = {name_key(p.relative_to(root).as_posix()) for p in split.validation}
    val_prints = np.stack([image_fingerprint(read_image(p)) for p in split.validation])
    for path in split.training:
        assert path.resolve() not in held
        assert name_key(path.relative_to(root).as_posix()) not in val_keys
        assert (val_prints @ image_fingerprint(read_image(path))).max() < NEAR_DUPLICATE_CORRELATION
