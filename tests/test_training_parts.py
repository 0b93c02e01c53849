"""Training building blocks: homographies, offsets, mining, loss, schedules, samples."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import describe

from giftcli.data.synthetic_views import project_points
from giftcli.model.group_sampling import GIFT_GRID, GroupGrid
from giftcli.model.registry import architecture
from giftcli.training.homography_modes import (
    AUTHORS_MODES,
    MOTION_MIXES,
    MotionMode,
    local_scale_rotation,
    sample_motion,
)
from giftcli.training.samples import (
    DOG_SIZES,
    ImagePool,
    SampleConfig,
    draw_sizes,
    make_sample,
    simulate_detections,
)
from giftcli.training.schedule import exclusion_radius, learning_rate
from giftcli.training.train_config import (
    DistillConfig,
    ModelChanges,
    Stage2Config,
    TrainConfig,
    TrainConfigError,
)
from giftcli.training.triplet_loss import exclusion_mask, mine_violator, triplet_loss


def test_authors_mode_probabilities_sum_to_one() -> None:
    assert sum(m.probability for m in AUTHORS_MODES) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(20))
def test_sampled_homography_maps_the_quad_onto_the_image(seed: int) -> None:
    rng = np.random.default_rng(seed)
    H, mode = sample_motion(320, 240, rng)
    assert mode in {m.name for m in AUTHORS_MODES}
    assert np.isfinite(H).all() and abs(np.linalg.det(H)) > 1e-8
    # image 1's centre comes from somewhere near image 0 (no wild warps)
    centre0 = project_points(np.linalg.inv(H), np.array([[160.0, 120.0]]))[0]
    assert np.all(np.abs(centre0 - [160, 120]) < 320)


def test_rotation_only_mode_gives_uniform_rotations_up_to_60_degrees() -> None:
    mode = (MotionMode("rot", 1.0, log2_scale=0.0, rotation_deg=60.0, rotation_uniform=True),)
    angles = []
    for seed in range(200):
        H, _ = sample_motion(320, 240, np.random.default_rng(seed), mode)
        scale, angle = local_scale_rotation(H, np.array([[160.0, 120.0]]))
        assert scale[0] == pytest.approx(1.0, abs=1e-6)
        angles.append(angle[0])
    angles = np.abs(angles)
    assert angles.max() <= 60.0 + 1e-6 and angles.max() > 50.0
    assert 20 < np.median(angles) < 40  # uniform on [0, 60]: median 30


@pytest.mark.parametrize("name", sorted(MOTION_MIXES))
def test_motion_mixes_are_distributions(name: str) -> None:
    modes = MOTION_MIXES[name]
    assert sum(m.probability for m in modes) == pytest.approx(1.0)
    assert len({m.name for m in modes}) == len(modes)


@pytest.mark.parametrize("mix,max_turn", [("wide-half", 90.0), ("wide-full", 180.0)])
def test_wide_mixes_reach_large_zooms_and_turns(mix: str, max_turn: float) -> None:
    rng = np.random.default_rng(0)
    centre = np.array([[160.0, 120.0]])
    zooms, turns = [], []
    for _ in range(800):
        H, name = sample_motion(320, 240, rng, MOTION_MIXES[mix])
        scale, angle = local_scale_rotation(H, project_points(np.linalg.inv(H), centre))
        if name == "scale_wide":
            zooms.append(abs(np.log2(scale[0])))
        elif name == "rotate_wide":
            turns.append(abs(angle[0]))
    assert 150 < len(zooms) < 250 and 150 < len(turns) < 250  # a quarter each
    zooms, turns = np.array(zooms), np.array(turns)
    assert zooms.min() >= 0.5 - 1e-6 and zooms.max() <= 2.2 + 1e-6 and zooms.max() > 2.0
    assert turns.max() <= max_turn + 1e-6 and turns.max() > 0.9 * max_turn
    assert np.median(turns) == pytest.approx(max_turn / 2, rel=0.2)  # uniform


@pytest.mark.parametrize("scale,angle", [(1.0, 0.0), (0.5, 90.0), (2.0, -45.0), (0.7, 30.0)])
def test_local_scale_rotation_of_a_similarity(scale: float, angle: float) -> None:
    t = np.deg2rad(angle)
    H = np.eye(3)
    H[:2, :2] = scale * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    H[:2, 2] = [13.0, -7.0]
    s, a = local_scale_rotation(H, np.array([[5.0, 9.0], [100.0, 40.0]]))
    np.testing.assert_allclose(s, scale, rtol=1e-9)
    np.testing.assert_allclose(a, angle, atol=1e-9)


def test_local_scale_of_a_perspective_map_matches_finite_differences() -> None:
    H = np.array([[1.1, 0.2, 5.0], [-0.1, 0.9, 3.0], [1e-3, -5e-4, 1.0]])
    p = np.array([[60.0, 80.0]])
    eps = 1e-4
    jac = np.stack(
        [
            (project_points(H, p + [eps, 0]) - project_points(H, p - [eps, 0]))[0] / (2 * eps),
            (project_points(H, p + [0, eps]) - project_points(H, p - [0, eps]))[0] / (2 * eps),
        ],
        1,
    )
    s, _ = local_scale_rotation(H, p)
    assert s[0] == pytest.approx(np.sqrt(abs(np.linalg.det(jac))), rel=1e-6)


def test_mining_picks_the_last_violator_outside_the_exclusion_zone() -> None:
    d_pos2 = torch.tensor([0.2, 0.2, 0.2])
    d_neg2 = torch.tensor(
        [
            [0.1, 0.3, 2.0, 0.5],  # violators (< 0.7): 0, 1, 3 -> last is 3
            [0.1, 0.3, 2.0, 0.5],  # same, but 3 excluded -> 1
            [2.0, 2.0, 2.0, 2.0],  # no violator -> inactive
        ]
    )
    excluded = torch.tensor([[False] * 4, [False, False, False, True], [False] * 4])
    index, active = mine_violator(d_pos2, d_neg2, excluded, margin=0.5, rule="last")
    assert index.tolist()[:2] == [3, 1]
    assert active.tolist() == [True, True, False]


def test_random_mining_draws_every_violator_and_nothing_else() -> None:
    d_pos2 = torch.zeros(2000)
    d_neg2 = torch.tensor([0.1, 2.0, 0.3, 0.2, 0.4]).repeat(2000, 1)  # violators: 0, 2, 3, 4
    excluded = torch.zeros(2000, 5, dtype=torch.bool)
    excluded[:, 4] = True
    gen = torch.Generator().manual_seed(0)
    index, active = mine_violator(d_pos2, d_neg2, excluded, 0.5, "random", gen)
    assert active.all()
    counts = torch.bincount(index, minlength=5).tolist()
    assert counts[1] == counts[4] == 0
    assert all(550 < c < 780 for c in (counts[0], counts[2], counts[3]))  # ~667 each
    again, _ = mine_violator(
        d_pos2, d_neg2, excluded, 0.5, "random", torch.Generator().manual_seed(0)
    )
    assert torch.equal(index, again)


def test_exclusion_mask_is_a_disc_in_raster_order() -> None:
    mask = exclusion_mask(torch.tensor([[2.0, 1.0]]), (3, 5), radius_cells=1.01)
    grid = mask.reshape(3, 5)
    expected = torch.zeros(3, 5, dtype=torch.bool)
    expected[1, 2] = expected[0, 2] = expected[2, 2] = expected[1, 1] = expected[1, 3] = True
    assert torch.equal(grid, expected)


def test_triplet_loss_averages_over_nonzero_terms_only() -> None:
    d_pos2 = torch.tensor([0.0, 1.0, 0.0, 0.0])
    d_neg2 = torch.tensor([2.0, 1.0, 0.25, 0.0])
    active = torch.tensor([True, True, True, False])
    loss, nonzero = triplet_loss(d_pos2, d_neg2, active, margin=0.5)
    # terms: 0 (satisfied), 0.5, 0.25, inactive -> (0.5 + 0.25) / (2 + 1)
    assert nonzero == 2
    assert loss.item() == pytest.approx(0.75 / 3)


def test_schedules_follow_the_reference_shape() -> None:
    total = 20000
    assert learning_rate(0, total) == pytest.approx(1e-4)
    assert learning_rate(1000, total) == pytest.approx(5e-4)
    assert learning_rate(3000, total) == pytest.approx(1e-3)
    assert learning_rate(total, total) == pytest.approx(1e-4)
    lrs = [learning_rate(s, total) for s in range(5000, total, 500)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))
    assert exclusion_radius(0, total) == pytest.approx(2.0)
    assert exclusion_radius(2000, total) == pytest.approx(1.5)
    assert exclusion_radius(4000, total) == pytest.approx(1.0)
    assert exclusion_radius(total, total) == pytest.approx(1.0)


def texture_pool(tmp_path, texture: np.ndarray) -> ImagePool:
    """A training pool of two shifted copies of the texture."""
    import cv2

    paths = []
    for i in range(2):
        p = tmp_path / f"{i}.png"
        cv2.imwrite(str(p), np.roll(texture, 37 * i, axis=1)[:, :, ::-1])
        paths.append(p)
    return ImagePool(paths, max_side=320)


def test_sample_correspondences_follow_the_homography(tmp_path, texture) -> None:
    cfg = SampleConfig(width=160, height=120, num_points=64, label_noise_px=3.0, grid_interval=8)
    pool = texture_pool(tmp_path, texture)
    sample = make_sample(pool, 0, cfg, np.random.default_rng(3), GIFT_GRID)
    assert sample is not None
    assert sample.image0.shape == sample.image1.shape == (120, 160, 3)
    err = np.abs(project_points(sample.H_0to1, sample.points0) - sample.points1)
    assert err.max() <= 3.0 + 1e-9 and err.mean() > 0.1  # truncated label noise
    e = cfg.edge
    assert (sample.points0 > e).all() and (sample.points0[:, 0] < 160 - e).all()
    assert (sample.points0[:, 1] < 120 - e).all()
    rows, cols = sample.grid_shape
    assert sample.grid1.shape == (rows * cols, 2)
    np.testing.assert_allclose(np.diff(sample.grid1[:cols, 0]), 8)  # raster order, row 0 first
    assert np.all(sample.grid1[:cols, 1] == sample.grid1[0, 1])
    scale, angle = local_scale_rotation(sample.H_0to1, sample.points0)
    np.testing.assert_array_equal(sample.scale_offset, np.rint(np.log(scale) / np.log(0.5)))
    np.testing.assert_array_equal(sample.rotation_offset, np.rint(angle / 45))
    # simulated detections move with the homography's local scale and rotation
    exact = simulate_detections(
        sample, replace(cfg, window_noise=(0.0, 0.0)), np.random.default_rng(4)
    )
    n = len(sample.points0)
    np.testing.assert_allclose(exact.sizes1[:n] / exact.sizes0, scale)
    turn = (exact.angles1[:n] - exact.angles0 - angle + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(turn, 0.0, atol=1e-9)
    assert len(exact.sizes1) == len(exact.angles1) == n + rows * cols
    assert (exact.sizes0 >= DOG_SIZES[0]).all() and (exact.sizes0 <= DOG_SIZES[-1]).all()
    noisy = simulate_detections(sample, cfg, np.random.default_rng(4))
    spread = np.log2(noisy.sizes1[:n] / noisy.sizes0 / scale).std()
    assert 0.05 < spread < 0.2  # cfg.window_noise[0] = 0.1 octave


def test_sample_offsets_use_the_grid_steps(tmp_path, texture) -> None:
    """The stage-1 alignment counts rotations in the grid's own step, not a fixed 45 deg."""
    cfg = SampleConfig(width=160, height=120, num_points=64, modes=MOTION_MIXES["wide-full"])
    pool = texture_pool(tmp_path, texture)
    grid = GroupGrid(num_scales=3, scale_step=0.7, rotations_deg=(-10.0, 0.0, 10.0))
    differs = False
    for seed in range(4):
        sample = make_sample(pool, 0, cfg, np.random.default_rng(seed), grid)
        assert sample is not None
        scale, angle = local_scale_rotation(sample.H_0to1, sample.points0)
        np.testing.assert_array_equal(sample.rotation_offset, np.rint(angle / 10.0))
        np.testing.assert_array_equal(sample.scale_offset, np.rint(np.log(scale) / np.log(0.7)))
        differs |= bool((sample.rotation_offset != np.rint(angle / 45.0)).any())
    assert differs  # turns of 5 deg and more: 10 and 45 deg steps disagree


def test_drawn_sizes_follow_their_quantile_table() -> None:
    rng = np.random.default_rng(0)
    sizes = draw_sizes(DOG_SIZES, 200_000, rng)
    quantiles = np.quantile(sizes, np.linspace(0, 1, len(DOG_SIZES)))
    np.testing.assert_allclose(quantiles, DOG_SIZES, rtol=0.02)
    # a two-entry table is log-uniform: its log2 has the mean and spread of a uniform
    logs = np.log2(draw_sizes((2.0, 32.0), 200_000, rng))
    assert abs(logs.mean() - 3.0) < 0.01 and abs(logs.std() - 4 / np.sqrt(12)) < 0.01


def test_stage2_distances_are_those_of_the_descriptors_describe_writes(tmp_path, texture) -> None:
    """gift-xf's loss sees its whole descriptor: keypoint patch, window centre, embedding."""
    from giftcli.model.descriptor_models import build_model
    from giftcli.model.weights import load_xfeat_state
    from giftcli.training.loss_terms import stage2_terms

    cfg = SampleConfig(width=160, height=128, num_points=24, grid_interval=16)
    sample = make_sample(
        texture_pool(tmp_path, texture), 0, cfg, np.random.default_rng(5), GIFT_GRID
    )
    assert sample is not None
    torch.manual_seed(0)
    model = build_model(architecture("gift-xf"))
    model.extractor.net.load_state_dict(load_xfeat_state()[0])
    model.eval()
    mining = (0.5, "random", torch.Generator().manual_seed(0))
    with torch.no_grad():
        d_pos2, _, _ = stage2_terms(
            model, sample, 2.0, mining, np.random.default_rng(6), cfg, "cpu"
        )
    det = simulate_detections(sample, cfg, np.random.default_rng(6))
    n = len(sample.points0)
    e0 = describe(model, sample.image0, sample.points0, det.sizes0, det.angles0)
    e1 = describe(model, sample.image1, sample.points1, det.sizes1[:n], det.angles1[:n])
    assert e0.shape[1] == 64 + 64 + 128
    np.testing.assert_allclose(d_pos2.numpy(), ((e0 - e1) ** 2).sum(1), atol=1e-4)


@pytest.mark.parametrize(
    ("config", "stage1_from", "stage2_from", "message"),
    [
        (TrainConfig(model="gift-xf", changes=ModelChanges(centre_share=1.0)), None, None,
         "no group CNNs to train"),
        (TrainConfig(model="vcnn", changes=ModelChanges(centre_share=0.5)), None, None,
         "no group embedder"),
        (TrainConfig(model="gift", changes=ModelChanges(window_depth=4)), None, None,
         "fixed group windows"),
        (TrainConfig(model="gift-xf"), Path("s1.pt"), None, "no stage 1 to take"),
        (TrainConfig(model="gift-xf", stage2=Stage2Config(freeze_embedder=True)), None, None,
         "nothing to train"),
        (TrainConfig(model="gift-xf", stage2=Stage2Config(tune_blocks=("block5",),
         freeze_embedder=True)), None, None, "must come from a trained one"),
        (TrainConfig(model="gift-dw", distill=DistillConfig(steps=5)), None, None,
         "this model has none"),
        (TrainConfig(model="gift-dw", distill=DistillConfig(blocks=("block5",))), None, None,
         "no patch backbone"),
        (TrainConfig(model="gift-xf-fast"), None, None, "unknown model"),
        (TrainConfig(model="gift-xf-s", distill=DistillConfig(teacher_patch=128)), None, None,
         "give it steps"),
        (TrainConfig(model="gift-xf-lite", distill=DistillConfig(steps=5, teacher_patch=32)),
         None, None, "larger than the model's 32 px"),
        (TrainConfig(model="gift-xf-lite", distill=DistillConfig(steps=5)), None,
         Path("w.pt"), "no group CNNs to take"),
    ],
)  # fmt: skip
def test_a_run_that_does_not_fit_its_model_is_refused(config, stage1_from, stage2_from, message):
    """The library checks a run once, before anything is written: a centre share of 1
    (``gift-xf-fast``'s) leaves stage 2 nothing, each stage's options need a model that
    has what they train."""
    with pytest.raises(TrainConfigError, match=message):
        config.checked_settings(stage1_from, stage2_from)


def test_a_run_s_config_keeps_each_stage_s_part_apart():
    """The shared settings at the top, each stage's own under its name, the architecture's
    changes under ``changes``; the changes and tuned blocks reach the model's settings."""
    config = TrainConfig(
        model="gift-xf",
        changes=ModelChanges(centre_share=0.5, window_depth=6),
        stage2=Stage2Config(steps=7, tune_blocks=("block5",)),
    )
    settings = config.checked_settings()
    assert settings.embeds and settings.centre_share == 0.5 and settings.window.depth == 6
    assert settings.tuned_blocks == ("block5",)
    d = config.to_dict()
    assert d["stage2"]["steps"] == 7 and d["stage1"]["steps"] == 1000 and d["distill"]["steps"] == 0
    assert d["changes"]["centre_share"] == 0.5 and d["validation"]["every"] == 200
    assert config.plain_steps == 1007
    assert TrainConfig().checked_settings() == architecture(TrainConfig().model)
    lite = TrainConfig(model="gift-xf-lite", distill=DistillConfig(steps=5, teacher_patch=64))
    assert not lite.checked_settings().embeds  # distillation alone trains it
