"""Keypoint patches: their geometry under turns and zoom, their settings, and gift-xf's reading."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import SHIPPED_WEIGHTS, describe, make_texture, rotate_clockwise

from giftcli.features.descriptors import load_descriptor
from giftcli.model.descriptor_models import build_model
from giftcli.model.group_features import sample_feature_map
from giftcli.model.keypoint_patches import PatchReading, keypoint_patches, patch_features
from giftcli.model.model_settings import ModelSettings
from giftcli.model.networks import normalize_image
from giftcli.model.registry import architecture
from giftcli.model.weights import load_model, load_xfeat_state, register_weights
from giftcli.model.xfeat import XFeatBackbone, image_descriptors

READING = PatchReading(size=32, extent=8.0, share=0.5)
XY = np.array([[80.0, 60.0], [140.0, 100.0], [110.0, 80.0], [60.0, 110.0], [170.0, 50.0]])
SIZES = np.array([4.0, 6.0, 12.0, 20.0, 30.0])  # pyramid levels 0, 0, 1, 2, 2
ANGLES = np.array([10.0, 100.0, 200.0, 300.0, 50.0])


def test_a_patch_follows_its_keypoint_through_a_90_degree_turn() -> None:
    """The patch of a keypoint turned with its image (OpenCV angle 90 degrees more) is
    the same patch, at every pyramid level (odd image sides: halving commutes with the
    turn); read upright, the patches differ."""
    image = make_texture(161, 225, seed=3)
    image_t, xy_t = rotate_clockwise(image, XY, 1)
    p0 = keypoint_patches(image, XY, SIZES, ANGLES, READING)
    p1 = keypoint_patches(image_t, xy_t, SIZES, (ANGLES + 90.0) % 360, READING)
    assert p0.shape == (len(XY), 32, 32) and p0.dtype == np.float32
    assert p0.min() >= 0.0 and p0.max() <= 1.0
    error = np.abs(p0 - p1).max(axis=(1, 2))
    assert error.max() < 0.02, error
    upright = keypoint_patches(image_t, xy_t, SIZES, None, READING)
    assert (np.abs(p0 - upright).max(axis=(1, 2)) > 10 * error.max()).all()


def test_a_patch_covers_the_same_ground_under_zoom() -> None:
    """Halving the image and the keypoint's diameter gives nearly the same patch (one
    pyramid level coarser), and a patch of the wrong extent does not."""
    image = make_texture(240, 320, seed=5)
    small = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)
    xy = np.array([[160.0, 120.0], [100.0, 90.0], [220.0, 150.0]])
    sizes = np.array([12.0, 16.0, 24.0])
    p0 = keypoint_patches(image, xy, sizes, ANGLES[:3], READING)
    p1 = keypoint_patches(small, xy / 2 - 0.25, sizes / 2, ANGLES[:3], READING)
    wrong = keypoint_patches(small, xy / 2 - 0.25, sizes, ANGLES[:3], READING)
    corr = [np.corrcoef(a.ravel(), b.ravel())[0, 1] for a, b in zip(p0, p1, strict=True)]
    corr_wrong = [np.corrcoef(a.ravel(), b.ravel())[0, 1] for a, b in zip(p0, wrong, strict=True)]
    assert min(corr) > 0.9, corr  # measured 0.97-0.99
    assert max(corr_wrong) < min(corr) - 0.2, corr_wrong


def test_patch_reading_settings_are_checked_and_round_trip() -> None:
    for bad in ({"size": 48}, {"size": 0}, {"extent": 0.0}, {"share": 0.0}, {"share": 1.0}):
        with pytest.raises(ValueError):
            replace(READING, **bad)
    settings = architecture("gift-xf")
    assert settings.patch is not None
    assert ModelSettings.from_dict(settings.to_dict()) == settings
    assert "patch" not in architecture("gift-dw").to_dict()  # older manifests stay as they were
    with pytest.raises(ValueError, match="needs a 'gift' model"):
        replace(architecture("vcnn"), patch=READING)
    upright = architecture("gift-xf-s")
    assert upright.patch.blocks and upright.image_share
    assert ModelSettings.from_dict(upright.to_dict()) == upright
    assert "blocks" not in settings.to_dict()["patch"] and "image_share" not in settings.to_dict()
    own_cnn = architecture("gift-dw")
    for base, changes, message in (
        (upright, {"patch": replace(upright.patch, blocks=("block9",))}, "unknown backbone"),
        (own_cnn, {"patch": replace(READING, blocks=("block_fusion",))}, "patch backbone"),
        (own_cnn, {"image_share": 0.3}, "needs a 'gift' model on a pretrained"),
        (upright, {"image_share": 0.8}, "leave nothing to the group embedding"),
        (upright, {"image_share": 1.0}, "image_share must be in"),
    ):
        with pytest.raises(ValueError, match=message):
            replace(base, **changes)


@pytest.fixture(scope="module")
def gift_xf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """gift-xf and gift-xf-s with seeded group CNNs (and patch block) over XFeat's
    published backbone."""
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("w")
    for name in ("gift-xf", "gift-xf-s"):
        register_weights(name, build_model(architecture(name)), folder / f"{name}.pt")
    return folder


def test_gift_xf_puts_its_patch_features_first_with_their_share(gift_xf: Path) -> None:
    model, _ = load_model("gift-xf", directory=gift_xf)
    reading = model.settings.patch
    image = make_texture(161, 225, seed=3)
    desc = describe(model, image, XY, SIZES, ANGLES)
    assert desc.shape == (len(XY), model.dim) and model.dim == 64 + model.embedder.out_dim
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    patches = patch_features(model.extractor, image, XY, SIZES, ANGLES, reading).numpy()
    np.testing.assert_allclose(desc[:, :64], reading.share**0.5 * patches, atol=1e-6)
    backbone = XFeatBackbone()
    backbone.net.load_state_dict(load_xfeat_state()[0])
    again = patch_features(backbone.eval(), image, XY, SIZES, ANGLES, reading).numpy()
    np.testing.assert_allclose(again, patches, atol=1e-6)  # the model's backbone is XFeat's


def test_gift_xf_descriptors_follow_a_90_degree_turn(gift_xf: Path) -> None:
    """Whole descriptors (patch, window centre and embedding) of keypoints turned with
    their image are the originals', far from the others' (gift-xf-fast's too); gift-xf-s's
    patches stay upright."""
    image = make_texture(161, 225, seed=3)
    image_t, xy_t = rotate_clockwise(image, XY, 1)
    for name in ("gift-xf", "gift-xf-fast"):
        model, _ = load_model(name, directory=gift_xf)
        d0 = describe(model, image, XY, SIZES, ANGLES)
        d1 = describe(model, image_t, xy_t, SIZES, (ANGLES + 90.0) % 360)
        cos = d0 @ d1.T
        others = np.where(np.eye(len(XY), dtype=bool), -np.inf, cos).max(1)
        assert np.diag(cos).min() > 0.99, (name, np.diag(cos))
        assert others.max() < np.diag(cos).min() - 0.05, (name, others)  # measured 0.85-0.93
    upright, _ = load_model("gift-xf-s", directory=gift_xf)
    u0 = describe(upright, image, XY, SIZES, ANGLES)
    u1 = describe(upright, image, XY, SIZES, ANGLES + 90.0)
    np.testing.assert_allclose(u0, u1, atol=1e-6)  # angles are not used


def test_gift_xf_fast_reads_the_patch_and_its_quarter_turn_warps(gift_xf: Path) -> None:
    """gift-xf-fast: no group CNNs and no weights of its own; after the patch come
    XFeat's features on the warps of the keypoint's group elements placed with each
    reference size: at a quarter-turn angle and the largest reference size, the image
    turned by that angle at full resolution (for the other reference too where the
    keypoint is that small), 2 half-octave levels coarser where it is not."""
    model, digest = load_model("gift-xf-fast", directory=gift_xf)
    settings = model.settings
    assert model.embedder is None and model.dim == 64 + 64 * len(settings.centre_references)
    assert digest == load_xfeat_state()[1]  # XFeat's file is all it loads
    small, large = settings.centre_references
    image = make_texture(161, 225, seed=6)
    share = (1 - settings.patch.share) / 2
    for size in (small, large):
        sizes = np.full(len(XY), size)
        for turns in range(4):
            angles = np.full(len(XY), 90.0 * turns)
            desc = describe(model, image, XY, sizes, angles)
            np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
            patches = patch_features(model.extractor, image, XY, sizes, angles, settings.patch)
            np.testing.assert_allclose(
                desc[:, :64], settings.patch.share**0.5 * patches.numpy(), atol=1e-6
            )
            # OpenCV's angle a turns the keypoint's frame by -a: its upright view is the
            # image turned clockwise by a
            turned, xy_t = rotate_clockwise(image, XY, -turns % 4)
            with torch.no_grad():
                fmap = model.extractor(normalize_image(torch.from_numpy(turned[None])))
                full = sample_feature_map(fmap, torch.from_numpy(xy_t[None]).float(), 8)[0]
            full = share**0.5 * torch.nn.functional.normalize(full, dim=1).numpy()
            np.testing.assert_allclose(desc[:, 128:], full, atol=1e-5)
            if size == small:
                np.testing.assert_allclose(desc[:, 64:128], full, atol=1e-5)
            else:  # read 2 levels coarser: another feature
                assert np.abs(desc[:, 64:128] - full).max() > 0.05


def test_gift_xf_s_reads_its_patch_backbone_and_the_whole_image(gift_xf: Path) -> None:
    """gift-xf-s: upright patches through its own patch backbone, then XFeat's feature
    on the whole image (the ``xfeat`` descriptor), then the group part, at their shares."""
    model, _ = load_model("gift-xf-s", directory=gift_xf)
    settings = model.settings
    image = make_texture(161, 225, seed=4)
    desc = describe(model, image, XY, SIZES, ANGLES)
    assert model.dim == 64 + 64 + model.embedder.out_dim == desc.shape[1]
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    patches = patch_features(model.patch_extractor, image, XY, SIZES, None, settings.patch)
    np.testing.assert_allclose(desc[:, :64], settings.patch.share**0.5 * patches, atol=1e-6)
    published = patch_features(model.extractor, image, XY, SIZES, None, settings.patch)
    assert (patches - published).abs().max() > 0.05  # its own (here seeded) block reads them
    with torch.no_grad():
        whole = image_descriptors(model.extractor.net, image, XY).numpy()
    np.testing.assert_allclose(desc[:, 64:128], settings.image_share**0.5 * whole, atol=1e-6)
    xfeat = load_descriptor("xfeat", "cpu", SHIPPED_WEIGHTS, "fp32").describe(image, XY)
    np.testing.assert_allclose(whole, xfeat, atol=1e-6)
