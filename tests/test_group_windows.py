"""Group windows placed at the detected scale and orientation (giftcli/model/group_windows.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import describe, make_texture
from test_invariance import rotate_clockwise

from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DoGDetector
from giftcli.model.descriptor_models import build_model
from giftcli.model.group_features import fill_levels, group_features_from_warps
from giftcli.model.group_sampling import GIFT_GRID, GIFT_R_GRID, warp_group
from giftcli.model.group_windows import GroupWindow, select_windows, usable_depth, window_starts
from giftcli.model.networks import VanillaCNN
from giftcli.model.registry import architecture
from giftcli.types import Keypoints

DETECTOR = GroupWindow("detector", depth=8, reference_size=3.0)
CPU = torch.device("cpu")


def test_fixed_window_is_the_embedder_grid():
    assert GroupWindow().sample_grid(GIFT_GRID) == GIFT_GRID
    starts = window_starts(GroupWindow(), GIFT_GRID, 5, np.array([40.0]), np.array([90.0]), 1)
    assert [s.tolist() for s in starts] == [[0], [0]]


def test_detector_window_samples_the_full_circle_deeper():
    grid = DETECTOR.sample_grid(GIFT_GRID)
    assert grid.num_scales == 8 and grid.cyclic
    assert grid.rotations_deg == tuple(-180.0 + 45.0 * j for j in range(8))
    # gift-r is already cyclic: only the pyramid gets deeper
    assert DETECTOR.sample_grid(GIFT_R_GRID).rotations_deg == GIFT_R_GRID.rotations_deg


def test_scale_start_follows_the_keypoint_size():
    sizes = np.array([3.0, 6.0, 5.0, 12.0, 24.0, 96.0, 1.0, 0.0])
    scale_start, _ = window_starts(DETECTOR, GIFT_GRID, 8, sizes, None, len(sizes))
    # log2(size / 3) rounded, clipped to 0 .. 8 - 5; size 0 (not measured) -> 0
    assert scale_start.tolist() == [0, 1, 1, 2, 3, 3, 0, 0]
    # a shallower pyramid (small image) clips earlier
    assert window_starts(DETECTOR, GIFT_GRID, 6, sizes, None, 8)[0].tolist() == [
        0, 1, 1, 1, 1, 1, 0, 0
    ]  # fmt: skip


def test_rotation_window_is_centred_on_minus_the_angle():
    angles = np.array([0.0, 90.0, 270.0, 180.0, 22.0, 23.0, -1.0])
    _, rot_start = window_starts(DETECTOR, GIFT_GRID, 8, None, angles, len(angles))
    # rotations -180 + 45 j: 0 deg is index 4; the window is centre - 2 .. centre + 2
    centres = (rot_start + 2) % 8
    assert centres.tolist() == [4, 2, 6, 0, 4, 3, 4]
    # a cyclic embedder never moves its rotation window
    _, cyclic = window_starts(DETECTOR, GIFT_R_GRID, 8, None, angles, len(angles))
    assert not cyclic.any()


def test_scale_window_keeps_the_fixed_rotations():
    """``scale``: the pyramid deepens and the scale start moves; rotations stay -90..90."""
    window = GroupWindow("scale", depth=8, reference_size=3.0)
    grid = window.sample_grid(GIFT_GRID)
    assert grid.num_scales == 8 and grid.rotations_deg == GIFT_GRID.rotations_deg
    assert not window.follows_orientation(GIFT_GRID) and DETECTOR.follows_orientation(GIFT_GRID)
    sizes, angles = np.array([3.0, 12.0, 96.0]), np.array([90.0, 180.0, 270.0])
    scale_start, rot_start = window_starts(window, GIFT_GRID, 8, sizes, angles, 3)
    assert scale_start.tolist() == [0, 2, 3] and not rot_start.any()
    assert GroupWindow.from_dict(window.to_dict()) == window


@pytest.mark.parametrize("mode", ["scale", "detector"])
def test_only_the_detector_window_reads_the_orientation(mode):
    """The same keypoints at other DoG angles: ``scale`` descriptors stay the same,
    ``detector`` ones move, and both move with the size (seeded random weights)."""
    torch.manual_seed(0)
    dw = architecture("gift-dw")
    model = build_model(replace(dw, window=replace(dw.window, mode=mode))).eval()
    image = make_texture(96, 128, seed=4)
    xy = np.array([[40.0, 30.0], [80.0, 50.0], [64.0, 48.0]])
    sizes, angles = np.array([3.0, 6.0, 4.0]), np.array([0.0, 30.0, 200.0])
    base = describe(model, image, xy, sizes, angles)
    turned = describe(model, image, xy, sizes, angles + 90.0)
    larger = describe(model, image, xy, sizes * 4.0, angles)

    def moved(d):  # largest cosine distance to the base descriptors
        return float((1.0 - (d * base).sum(1)).max())

    # measured with these seeded weights: turned 0 (scale) / 2.0e-3 (detector), larger 1.2e-2
    if mode == "scale":
        np.testing.assert_allclose(turned, base, atol=1e-6)
    else:
        assert moved(turned) > 1e-3
    assert moved(larger) > 5e-3


def test_select_windows_gathers_the_right_elements():
    n, c, s, r = 3, 2, 8, 8
    feats = torch.arange(n * c * s * r, dtype=torch.float32).reshape(n, c, s, r)
    scale_start = torch.tensor([0, 3, 1])
    rot_start = torch.tensor([0, 6, 2])
    out = select_windows(feats, scale_start, rot_start, GIFT_GRID)
    assert out.shape == (n, c, 5, 5)
    for i in range(n):
        for a in range(5):
            for b in range(5):
                expected = feats[i, :, scale_start[i] + a, (rot_start[i] + b) % r]
                torch.testing.assert_close(out[i, :, a, b], expected)


def test_usable_depth_stops_where_the_cnn_cannot_normalise():
    grid = DETECTOR.sample_grid(GIFT_GRID)
    assert usable_depth(480, 360, grid, 2) == 8  # 1/128: 4x3 px -> 2x1 cells
    assert usable_depth(100, 80, grid, 2) == 5  # 1/32: 3x2 px -> 1x1 cell


@pytest.fixture(scope="module")
def rotated_pair():
    image = make_texture(240, 320, seed=3)
    detector = DoGDetector(max_keypoints=400)
    return image, detector.detect(image), detector


def _matched(desc0, desc1, kp0: Keypoints, kp1: Keypoints, image, turns: int) -> float:
    """Fraction of image-0 keypoints whose mutual NN in image 1 is their true match."""
    _, moved = rotate_clockwise(image, kp0.xy.astype(np.float64), turns)
    dist = np.linalg.norm(moved[:, None] - kp1.xy[None], axis=2)
    sim = desc0 @ desc1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    mutual = nn10[nn01] == np.arange(len(desc0))
    correct = dist[np.arange(len(desc0)), nn01] < 1.5
    return float((mutual & correct).mean())


def test_detector_windows_follow_a_half_turn(random_weights_dir, rotated_pair):
    """gift's half-circle embedder fails at 180 deg; centred on DoG's angle it does not."""
    image, kp0, detector = rotated_pair
    rotated, _ = rotate_clockwise(image, kp0.xy.astype(np.float64), 2)
    kp1 = detector.detect(rotated)
    scores = {}
    for name in ("gift", "gift-dw"):
        desc = load_descriptor(name, "cpu", random_weights_dir, precision="fp32")
        d0, d1 = desc.describe(image, kp0), desc.describe(rotated, kp1)
        scores[name] = _matched(d0, d1, kp0, kp1, image, 2)
    # measured: gift-dw 0.935, gift 0.02 (seeded random weights, 400 DoG keypoints)
    assert scores["gift-dw"] > 0.6
    assert scores["gift"] < 0.2


def test_interpolated_windows_blend_the_neighbouring_steps():
    window = GroupWindow("detector", interpolate=True)
    sizes, angles = np.array([3.0 * 2**1.25, 3.0]), np.array([-1.0, 22.5])
    scale_start, rot_start = window_starts(window, GIFT_GRID, 8, sizes, angles, 2)
    np.testing.assert_allclose(scale_start, [1.25, 0.0])
    np.testing.assert_allclose((rot_start + 2) % 8, [4.0, 3.5])  # 22.5 deg: half a step
    feats = torch.randn(2, 3, 8, 8)
    out = select_windows(
        feats, torch.from_numpy(scale_start), torch.from_numpy(rot_start), GIFT_GRID
    )
    whole = [torch.tensor([1, 0]), torch.tensor([2, 0])]
    r0 = torch.from_numpy(np.floor(rot_start)).long()
    lo = select_windows(feats, whole[0], r0, GIFT_GRID)
    hi_s = select_windows(feats, whole[1], r0, GIFT_GRID)
    hi_r = select_windows(feats, whole[0], (r0 + 1) % 8, GIFT_GRID)
    torch.testing.assert_close(out[0], 0.75 * lo[0] + 0.25 * hi_s[0])  # a quarter step up
    torch.testing.assert_close(out[1], 0.5 * lo[1] + 0.5 * hi_r[1])  # half a step round


def test_half_octave_levels_sit_between_the_octaves():
    window = GroupWindow("detector", depth=8, scale_substeps=2)
    grid = window.sample_grid(GIFT_GRID)
    assert grid.num_scales == 15 and window.span(GIFT_GRID) == 9
    np.testing.assert_allclose(grid.scales[::2], GIFT_GRID.scales + (0.5**5, 0.5**6, 0.5**7))
    np.testing.assert_allclose(grid.scales[1], 2**-0.5)
    # starts count half-octaves: a 3 * 2^1.5 px keypoint starts 3 levels deep, clipped to 15 - 9
    sizes = np.array([3.0, 3.0 * 2**1.5, 3.0 * 2**5])
    assert window_starts(window, GIFT_GRID, 15, sizes, None, 3)[0].tolist() == [0, 3, 6]
    # the window reads every second level: octaves apart, like the embedder's grid
    feats = torch.arange(15 * 8, dtype=torch.float32).reshape(1, 1, 15, 8)
    out = select_windows(feats, torch.tensor([3]), torch.tensor([0]), GIFT_GRID, 2)
    torch.testing.assert_close(out[0, 0, :, 0], feats[0, 0, [3, 5, 7, 9, 11], 0])
    assert GroupWindow.from_dict(window.to_dict()) == window
    assert "scale_substeps" not in GroupWindow("detector").to_dict()


def test_a_level_stride_runs_the_backbone_on_every_other_level(texture):
    """``level_stride`` 2: the warps of the odd levels are never made, the even levels'
    features are those of the full pyramid, and each odd level's is the mean of its two
    neighbours' (the coarsest level is computed whatever its parity)."""
    window = GroupWindow("detector", depth=6, level_stride=2)
    assert window.computed_levels(6) == (0, 2, 4, 5)
    assert window.computed_levels(11) == (0, 2, 4, 6, 8, 10)
    assert GroupWindow("detector", level_stride=4).computed_levels(11) == (0, 4, 8, 10)
    assert GroupWindow.from_dict(window.to_dict()) == window
    assert "level_stride" not in GroupWindow("detector").to_dict()  # manifests as they were
    with pytest.raises(ValueError, match="level_stride"):
        GroupWindow("detector", level_stride=0)
    grid = window.sample_grid(GIFT_GRID)
    kp = np.array([[50.0, 60.0], [200.3, 100.7], [120.0, 30.5]])
    full = warp_group(texture, kp, grid)
    levels = window.computed_levels(grid.num_scales)
    part = warp_group(texture, kp, grid, levels)
    r = grid.num_rotations
    assert part.levels == levels and len(part.images) == len(levels) * r
    for i, level in enumerate(levels):  # the same warps (the cumulative blur chain kept)
        for j in range(r):
            np.testing.assert_array_equal(part.images[i * r + j], full.images[level * r + j])
            np.testing.assert_array_equal(part.points[i * r + j], full.points[level * r + j])
    torch.manual_seed(0)
    cnn = VanillaCNN().eval()
    with torch.no_grad():
        everything = group_features_from_warps(cnn, full, CPU)
        filled = group_features_from_warps(cnn, part, CPU)
    assert filled.shape == everything.shape == (3, 32, grid.num_scales, r)
    torch.testing.assert_close(filled[:, :, list(levels)], everything[:, :, list(levels)])
    for odd in (1, 3):
        mean = (everything[:, :, odd - 1] + everything[:, :, odd + 1]) / 2
        torch.testing.assert_close(filled[:, :, odd], mean)
        assert not torch.allclose(filled[:, :, odd], everything[:, :, odd], atol=1e-3)
    with pytest.raises(ValueError, match="not increasing levels"):
        warp_group(texture, kp, grid, (2, 0))
    with pytest.raises(ValueError, match="do not span"):
        fill_levels(torch.zeros(grid.num_scales, 2), (0, 2, 4))
    # differentiable: a filled level passes its gradient half to each neighbour
    computed = torch.ones(3, 2, requires_grad=True)
    feats = torch.zeros(5, 2)
    feats[[0, 2, 4]] = computed
    fill_levels(feats, (0, 2, 4))
    feats[1].sum().backward()
    torch.testing.assert_close(computed.grad, torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.0, 0.0]]))
