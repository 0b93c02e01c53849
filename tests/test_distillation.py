"""The distillation stage: its view geometry, that it learns, and what ``gift train`` ships."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import make_texture

from giftcli.cli import cli
from giftcli.data.synthetic_views import rotation_homography, scale_homography
from giftcli.model.descriptor_models import build_model
from giftcli.model.registry import architecture
from giftcli.model.weights import (
    BACKBONE_PREFIX,
    PATCH_BACKBONE_PREFIX,
    load_model,
    load_xfeat_state,
    register_weights,
)
from giftcli.training.distillation import distillation_images, distillation_loss
from giftcli.training.homography_modes import local_scale_rotation

QUIET = ["-q", "--val-every", "1000"]


def test_views_turn_and_scale_the_keypoints_as_their_homography_does() -> None:
    """The view's keypoint angles are the image's plus the local rotation: OpenCV's
    keypoint angles grow clockwise on screen (y down), as the warp's turn does."""
    size = (480, 360)
    xy = np.array([[100.0, 80.0], [240.0, 180.0], [400.0, 300.0]])
    angles = np.array([0.0, 90.0, 350.0])
    scale, turn = local_scale_rotation(rotation_homography(30.0, size), xy)
    expected = np.array([30.0, 120.0, 20.0])
    got = (angles + turn) % 360.0
    np.testing.assert_allclose((got - expected + 180.0) % 360.0 - 180.0, 0.0, atol=1e-6)
    np.testing.assert_allclose(scale, 1.0, atol=1e-9)
    scale, turn = local_scale_rotation(scale_homography(2.5, size), xy)
    np.testing.assert_allclose(scale, 2.5, atol=1e-9)
    np.testing.assert_allclose((angles + turn) % 360.0, angles, atol=1e-6)


def published_gift_xf_s() -> torch.nn.Module:
    model = build_model(architecture("gift-xf-s"))
    published, _ = load_xfeat_state()
    model.extractor.net.load_state_dict(published)
    model.patch_extractor.net.load_state_dict(published)
    return model.eval()


def test_distillation_brings_the_patch_features_to_the_whole_image_ones(tmp_path: Path) -> None:
    """A few steps on one image lower the loss on views the steps did not see: the
    gradient reaches the patch backbone's block, and nothing else moves."""
    path = tmp_path / "texture.png"
    cv2.imwrite(str(path), make_texture(360, 480, seed=50))
    model = published_gift_xf_s()
    (item,) = distillation_images(model, [path])
    assert len(item.keypoints) >= 64

    def held_out_loss() -> float:
        with torch.no_grad():
            losses = [
                distillation_loss(model, item, step, np.random.default_rng([99, step]))[0].item()
                for step in range(3)
            ]
            return float(np.mean(losses))

    before = held_out_loss()
    blocks = model.patch_extractor.net.block_fusion
    model.requires_grad_(False)
    blocks.requires_grad_(True)
    optim = torch.optim.Adam(blocks.parameters(), lr=1e-3)
    for step in range(12):
        loss, _ = distillation_loss(model, item, step, np.random.default_rng([1, step]))
        optim.zero_grad()
        loss.backward()
        optim.step()
    after = held_out_loss()
    assert after < before - 2.0, (before, after)  # measured 11.4 -> 6.5 (AMD EPYC Zen 3)
    published, _ = load_xfeat_state()
    assert all(torch.equal(v, published[k]) for k, v in model.extractor.net.state_dict().items())


def test_a_student_on_small_patches_learns_the_large_patches_features(tmp_path: Path) -> None:
    """``gift-xf-lite``'s targets with a 64 px teacher are the published XFeat's features on
    ``gift-xf-fast``'s 64 px patches (same extent, same turns) exactly; its own 32 px
    patches start elsewhere."""
    path = tmp_path / "texture.png"
    cv2.imwrite(str(path), make_texture(360, 480, seed=51))
    published, _ = load_xfeat_state()
    student, teacher = (
        build_model(architecture("gift-xf-lite")),
        build_model(architecture("gift-xf-fast")),
    )
    for model in (student, teacher):
        model.extractor.net.load_state_dict(published)
    student.patch_extractor.net.load_state_dict(published)
    (item,) = distillation_images(student.eval(), [path], teacher_patch=64)
    kp = item.keypoints
    with torch.no_grad():
        expected = teacher.eval().patch_part(item.image, kp.xy, kp.sizes, kp.angles)
        own = student.patch_part(item.image, kp.xy, kp.sizes, kp.angles)
    torch.testing.assert_close(item.targets, expected, atol=1e-6, rtol=0)
    assert (own * expected).sum(1).mean() < 0.95


def gift_xf_file(folder: Path) -> Path:
    torch.manual_seed(3)
    path = folder / "gift-xf.pt"
    register_weights("gift-xf", build_model(architecture("gift-xf")), path)
    return path


def test_train_distils_the_patch_block_alone(tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        cv2.imwrite(str(images / f"img{i}.png"), make_texture(150, 200, seed=60 + i))
    start = gift_xf_file(tmp_path / "start")
    args = ["train", str(images), "--model", "gift-xf-s", "--stage2-from", str(start)]
    args += ["--stage2-steps", "0", "--distill-steps", "2", *QUIET]

    def run(name: str) -> Path:
        out = tmp_path / name / "gift-xf-s.pt"
        result = CliRunner().invoke(
            cli, [*args, "-o", str(out), "--run-dir", str(tmp_path / f"r{name}")]
        )
        assert result.exit_code == 0, result.output
        return out

    out = run("a")
    log = (tmp_path / "ra" / "log.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in log[1:]] == ["distill", "distill"]
    stored, before = torch.load(out, weights_only=True), torch.load(start, weights_only=True)
    embedder = [k for k in stored if k.startswith("embedder.")]
    assert embedder and all(torch.equal(stored[k], before[k]) for k in embedder)
    assert not any(k.startswith(BACKBONE_PREFIX) for k in stored)
    patch = {k for k in stored if k.startswith(PATCH_BACKBONE_PREFIX)}
    assert patch and all(k.startswith("patch_extractor.net.block_fusion.") for k in patch)
    published, _ = load_xfeat_state()
    model, _ = load_model("gift-xf-s", directory=out.parent)
    net = model.patch_extractor.net.state_dict()
    changed = [k for k, v in published.items() if not torch.equal(net[k], v)]
    assert "block_fusion.2.weight" in changed
    assert all(k.startswith("block_fusion.") and "running" not in k for k in changed), changed
    trained = json.loads(out.with_suffix(".train.json").read_text())
    assert trained["config"]["distill"]["steps"] == 2 and trained["stage2_from"] == str(start)
    again = torch.load(run("b"), weights_only=True)  # seeded: the same weights again
    assert all(torch.equal(again[k], v) for k, v in stored.items())


@pytest.mark.parametrize("model", ["gift-xf", "gift-dw"])
def test_distillation_needs_a_patch_backbone(tmp_path: Path, model: str) -> None:
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), make_texture(120, 160, seed=1))
    cv2.imwrite(str(images / "b.png"), make_texture(120, 160, seed=2))
    args = ["train", str(images), "-o", str(tmp_path / "w.pt"), "--model", model]
    result = CliRunner().invoke(cli, [*args, "--distill-steps", "5", "-q"])
    assert result.exit_code == 2
    assert f"--model {model}: distillation trains a patch backbone" in result.output
    assert not (tmp_path / "w.pt").exists()


def test_distillation_trains_the_blocks_it_is_given(tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), make_texture(150, 200, seed=70))
    cv2.imwrite(str(images / "b.png"), make_texture(150, 200, seed=71))
    out = tmp_path / "w" / "gift-xf-s.pt"
    args = ["train", str(images), "-o", str(out), "--model", "gift-xf-s", "--stage2-steps", "0"]
    blocks = ["--distill-block", "block5", "--distill-block", "block_fusion"]
    run = ["--distill-steps", "1", "--run-dir", str(tmp_path / "run"), *QUIET]
    result = CliRunner().invoke(cli, [*args, *blocks, *run])
    assert result.exit_code == 0, result.output
    stored = torch.load(out, weights_only=True)
    trained = {k.split(".")[2] for k in stored if k.startswith(PATCH_BACKBONE_PREFIX)}
    assert trained == {"block5", "block_fusion"}
    model, _ = load_model("gift-xf-s", directory=out.parent)
    assert model.settings.patch.blocks == ("block5", "block_fusion")
    other = ["train", str(images), "-o", str(tmp_path / "x.pt"), "--model", "gift-xf"]
    result = CliRunner().invoke(cli, [*other, *blocks, "-q"])
    assert result.exit_code == 2
    assert "--model gift-xf: it has no patch backbone" in result.output
