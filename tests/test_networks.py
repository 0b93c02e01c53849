"""The networks: shapes, parameter counts, unit norm, determinism, group-conv equivariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import describe, make_texture

from giftcli.model.group_features import compute_group_features, group_features_from_warps
from giftcli.model.group_sampling import GIFT_GRID, warp_group
from giftcli.model.networks import (
    BilinearGroupEmbedder,
    GroupCNNBranch,
    GroupConv,
    InputTooSmallError,
    InstanceNorm,
    VanillaCNN,
    l2_normalize,
    normalize_image,
)
from giftcli.model.weights import load_model

CPU = torch.device("cpu")


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def random_images(batch: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, height, width, 3), generator=gen, dtype=torch.uint8)


def test_parameter_counts():
    # The numbers of the reference implementation.
    assert n_params(VanillaCNN()) == 65_200
    assert n_params(BilinearGroupEmbedder()) == 358_808
    assert n_params(BilinearGroupEmbedder(cyclic=True)) == 358_808
    assert n_params(GroupCNNBranch(out_channels=8)) == 177_096
    assert n_params(GroupCNNBranch(out_channels=16)) == 181_712


def test_normalize_image():
    img = torch.tensor([[[[0, 127, 255]]]], dtype=torch.uint8)  # (1, 1, 1, 3)
    out = normalize_image(img)
    assert out.shape == (1, 3, 1, 1)
    torch.testing.assert_close(out.flatten(), torch.tensor([-127 / 128, 0.0, 1.0]))


@pytest.mark.parametrize("size", [(48, 64), (47, 63)])
def test_cnn_shape_and_unit_norm(size):
    torch.manual_seed(0)
    cnn = VanillaCNN().eval()
    with torch.no_grad():
        out = cnn(normalize_image(random_images(2, *size)))
    assert out.shape == (2, 32, size[0] // 2, size[1] // 2)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2, size[0] // 2, size[1] // 2))


def plain_pytorch_cnn(cnn: VanillaCNN) -> torch.nn.Sequential:
    """The same layers with PyTorch's own ``nn.InstanceNorm2d``, as the reference has them."""
    layers = []
    for layer in cnn.layers:
        if isinstance(layer, torch.nn.Conv2d):
            channels = layer.out_channels
        layers.append(
            torch.nn.InstanceNorm2d(channels) if isinstance(layer, InstanceNorm) else layer
        )
    return torch.nn.Sequential(*layers)


def test_instance_norm_matches_pytorch():
    x = torch.randn(2, 16, 37, 41) * 3 + 5
    expected = torch.nn.functional.instance_norm(x)
    for layout in (torch.contiguous_format, torch.channels_last):
        xl = x.contiguous(memory_format=layout)
        with torch.no_grad():
            out = InstanceNorm(inplace=True)(xl.clone(memory_format=layout))
        assert out.is_contiguous(memory_format=layout)
        torch.testing.assert_close(out, expected, atol=2e-6, rtol=0)
        kept = xl.clone(memory_format=layout)
        InstanceNorm()(kept)
        torch.testing.assert_close(kept, xl, rtol=0, atol=0)  # not in place by default


def test_instance_norm_gradient_matches_pytorch():
    x = torch.randn(2, 8, 20, 30, requires_grad=True)
    weight = torch.randn(2, 8, 20, 30)
    (InstanceNorm(inplace=True)(x * 1.0) * weight).sum().backward()
    ours, x.grad = x.grad, None
    (torch.nn.functional.instance_norm(x) * weight).sum().backward()
    torch.testing.assert_close(ours, x.grad, atol=1e-5, rtol=1e-4)


def test_cnn_matches_plain_pytorch_on_a_large_warp():
    """Channels-last with our InstanceNorm gives PyTorch's NCHW result (within 1e-5).

    A 45-degree warp is the hard case: a large map, half of it constant border. PyTorch's
    own channels-last batch norm is off by ~1e-3 there.
    """
    torch.manual_seed(0)
    cnn = VanillaCNN().eval()
    image = warp_group(make_texture(200, 260), np.zeros((0, 2)), GIFT_GRID).images[1]
    x = normalize_image(torch.from_numpy(image[None]))
    with torch.no_grad():
        ours = cnn(x)
        plain = l2_normalize(plain_pytorch_cnn(cnn)(x.contiguous()))
    assert ours.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(ours, plain, atol=1e-5, rtol=0)


def test_cnn_input_too_small():
    """InstanceNorm needs two cells after pooling; less is a clear error, not torch's."""
    cnn = VanillaCNN().eval()
    with torch.no_grad():
        assert cnn(torch.randn(1, 3, 2, 4)).shape == (1, 32, 1, 2)
        with pytest.raises(InputTooSmallError, match="a 3x3 px input is too small"):
            cnn(torch.randn(1, 3, 3, 3))


def test_vcnn_shape():
    cnn = VanillaCNN((32, 64, 128, 128), (0, 1, 2)).eval()
    with torch.no_grad():
        out = cnn(normalize_image(random_images(1, 64, 80)))
    assert out.shape == (1, 128, 8, 10)
    assert cnn.stride == 8


def test_cnn_batch_size_independent():
    """InstanceNorm statistics are per image: batching changes nothing."""
    torch.manual_seed(0)
    cnn = VanillaCNN().eval()
    images = normalize_image(random_images(3, 40, 56))
    with torch.no_grad():
        batched = cnn(images)
        single = torch.cat([cnn(images[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(batched, single, atol=1e-5, rtol=0)


@pytest.mark.parametrize("cyclic", [False, True])
def test_embedder_shape_unit_norm_batch_independent(cyclic):
    torch.manual_seed(0)
    emb = BilinearGroupEmbedder(cyclic=cyclic).eval()
    rotations = 8 if cyclic else 5
    feats = torch.randn(7, 32, 5, rotations)
    with torch.no_grad():
        out = emb(feats)
        pieces = torch.cat([emb(feats[:3]), emb(feats[3:4]), emb(feats[4:])])
    assert out.shape == (7, 128)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(7))
    torch.testing.assert_close(out, pieces, atol=1e-6, rtol=0)


def test_embedder_centre_share_splits_the_cosine_between_centre_and_embedding():
    torch.manual_seed(0)
    plain = BilinearGroupEmbedder(64).eval()
    shared = BilinearGroupEmbedder(64, centre_share=0.3).eval()
    shared.load_state_dict(plain.state_dict())
    feats = torch.randn(6, 64, 5, 5)
    with torch.no_grad():
        out, embedded = shared(feats), plain(feats)
    assert out.shape == (6, 64 + 128) and shared.out_dim == 192
    torch.testing.assert_close(out.norm(dim=1), torch.ones(6))
    centre = l2_normalize(feats[:, :, 0, 2], 1)  # first scale, middle rotation
    expected = 0.3 * centre @ centre.T + 0.7 * embedded @ embedded.T
    torch.testing.assert_close(out @ out.T, expected, atol=1e-5, rtol=0)
    moved = feats.clone()
    moved[:, :, 1:, :] = torch.randn(6, 64, 4, 5)  # elsewhere: the centre part stays
    with torch.no_grad():
        torch.testing.assert_close(shared(moved)[:, :64], out[:, :64])
    with pytest.raises(ValueError, match="centre_share"):
        BilinearGroupEmbedder(centre_share=1.0)


def test_gift_describe(random_weights_dir, texture):
    model, _ = load_model("gift", directory=random_weights_dir)
    rng = np.random.default_rng(0)
    kp = rng.uniform([0, 0], [texture.shape[1] - 1, texture.shape[0] - 1], (50, 2))
    desc = describe(model, texture, kp)
    assert desc.shape == (50, 128) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(describe(model, texture, kp), desc)  # deterministic
    # One point at a time gives the same descriptors (no batch effects).
    np.testing.assert_allclose(describe(model, texture, kp[:1]), desc[:1], atol=1e-6)
    # Batched same-size warps and the reference's 25 batch-1 passes agree.
    np.testing.assert_allclose(describe(model, texture, kp, batched=False), desc, atol=1e-5)
    assert describe(model, texture, np.zeros((0, 2))).shape == (0, 128)


def test_vcnn_describe(random_weights_dir, texture):
    model, _ = load_model("vcnn", directory=random_weights_dir)
    kp = np.array([[10.0, 20.0], [100.5, 50.25], [319.0, 239.0]])
    desc = describe(model, texture, kp)
    assert desc.shape == (3, 128) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(describe(model, texture, kp), desc)
    assert describe(model, texture, np.zeros((0, 2))).shape == (0, 128)


def test_group_features_layout(texture):
    """(N, C, S, R), and element [s, r] is the CNN sampled in warp s * R + r."""
    torch.manual_seed(0)
    cnn = VanillaCNN().eval()
    kp = np.array([[50.0, 60.0], [200.3, 100.7]])
    feats = compute_group_features(cnn, texture, kp, GIFT_GRID, CPU)
    assert feats.shape == (2, 32, 5, 5)
    warps = warp_group(texture, kp, GIFT_GRID)
    with torch.no_grad():
        fmap = cnn(normalize_image(torch.from_numpy(warps.images[7][None])))  # s = 1/2, 0 deg
    x, y = (warps.points[7][0] + 0.5) / 2 - 0.5  # first point, in feature-map cells
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    f = fmap[0]
    expected = (
        f[:, y0, x0] * (1 - fx) * (1 - fy)
        + f[:, y0, x0 + 1] * fx * (1 - fy)
        + f[:, y0 + 1, x0] * (1 - fx) * fy
        + f[:, y0 + 1, x0 + 1] * fx * fy
    )
    torch.testing.assert_close(feats[0, :, 1, 2], expected, atol=1e-5, rtol=0)
    empty = group_features_from_warps(cnn, warp_group(texture, np.zeros((0, 2)), GIFT_GRID), CPU)
    assert empty.shape == (0, 32, 5, 5)


def test_group_conv_circular_is_equivariant():
    """Lemma 2: with circular padding a group conv commutes with cyclic rotation shifts."""
    torch.manual_seed(0)
    conv = GroupConv(16, 24, cyclic=True)
    branch = GroupCNNBranch(16, out_channels=8, cyclic=True)
    emb = BilinearGroupEmbedder(16, cyclic=True)
    x = torch.randn(4, 16, 5, 8)
    with torch.no_grad():
        for k in range(1, 8):
            shifted = torch.roll(x, k, dims=3)
            torch.testing.assert_close(conv(shifted), torch.roll(conv(x), k, dims=3))
            torch.testing.assert_close(branch(shifted), torch.roll(branch(x), k, dims=3))
            torch.testing.assert_close(emb(shifted), emb(x))  # pooled: invariant
        # A shift along the (zero-padded) scale axis is not an exact symmetry.
        assert (conv(torch.roll(x, 1, dims=2)) - torch.roll(conv(x), 1, dims=2)).abs().max() > 0.1


def test_group_conv_zero_padded_equivariant_on_inner_elements():
    """With zero padding, a shift by one is reproduced only away from the rotation border."""
    torch.manual_seed(0)
    conv = GroupConv(16, 24, cyclic=False)
    x = torch.randn(4, 16, 5, 5)
    shifted = torch.cat([torch.randn(4, 16, 5, 1), x[..., :4]], dim=3)  # x'[r] = x[r - 1]
    with torch.no_grad():
        y, y_shifted = conv(x), conv(shifted)
    # Output r of the shifted input sees inputs r-1..r+1 = x[r-2..r]: equal for r = 2, 3.
    torch.testing.assert_close(y_shifted[..., 2:4], y[..., 1:3])
    assert (y_shifted[..., 4] - y[..., 3]).abs().max() > 0.1  # x[4] fell off the border
    assert (y_shifted[..., 1] - y[..., 0]).abs().max() > 0.1  # the new x'[0] entered
