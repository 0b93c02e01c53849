"""The GIFT networks: the vanilla CNN, the group CNNs and bilinear pooling.

Pure ``nn.Module`` code: no I/O, no device choice, no image handling.

Precision: every network runs in the dtype of its input (float32 or bfloat16). Weights
stay float32 (the master copy training updates) and are cast per call; InstanceNorm
accumulates its statistics in float32 (in double in the fused kernel of
giftcli/model/fused_norm.py), and the outputs are L2-normalised in float32. See
giftcli/model/precision.py and docs/performance.md.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from giftcli.model import fused_norm


def l2_normalize(x: torch.Tensor, dim: int = 1, eps: float = 1e-6) -> torch.Tensor:
    """Divide by the L2 norm along ``dim``, the norm clamped at ``eps``."""
    return x / x.norm(dim=dim, keepdim=True).clamp_min(eps)


class CastConv2d(nn.Conv2d):
    """``nn.Conv2d`` that runs in its input's dtype: float32 weights cast per call.

    Same parameters and state-dict keys as ``nn.Conv2d``; gradients reach the float32
    weights through the cast.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bias = None if self.bias is None else self.bias.to(x.dtype)
        return self._conv_forward(x, self.weight.to(x.dtype), bias)


def relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU; for bfloat16 without autograd, a clamp of its int16 bit pattern.

    A bfloat16 is negative exactly when its int16 view is, and zero maps to +0.0, so
    the clamp is the exact ReLU, about 10x faster than PyTorch's bfloat16 kernel on the
    CPU (docs/performance.md).
    """
    if x.dtype == torch.bfloat16 and not torch.is_grad_enabled():
        x.view(torch.int16).clamp_(min=0)
        return x
    return F.relu(x, inplace=True)


class ReLU(nn.Module):
    """In-place ReLU module over :func:`relu_`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return relu_(x)


class InputTooSmallError(ValueError):
    """An input smaller than the CNN can normalise (InstanceNorm needs 2+ cells)."""


class InstanceNorm(nn.Module):
    """``nn.InstanceNorm2d`` (no affine, no running statistics) for channels-last maps.

    Same output and no parameters (weights saved with ``nn.InstanceNorm2d`` load
    as they are), but it keeps the memory format, so that every conv of
    :class:`VanillaCNN` runs channels-last, and it computes mean and variance in two
    cascaded-sum passes: PyTorch's channels-last batch-norm kernel sums sequentially and
    is off by up to 5e-3 on a 600x600 map. ``inplace`` (like ``nn.ReLU``'s) overwrites
    the input when autograd is off; a channels-last CPU map is then normalised by the
    fused native kernel of :mod:`giftcli.model.fused_norm` (two passes, sums in double)
    where it is available. A bfloat16 input otherwise goes through PyTorch's group norm
    (one group per channel), which accumulates in float32 and keeps the memory format.
    ``forward(x, relu=True)`` applies the ReLU that follows, fused where the kernel runs.
    See docs/performance.md.
    """

    def __init__(self, eps: float = 1e-5, inplace: bool = False) -> None:
        super().__init__()
        self.eps = eps
        self.inplace = inplace

    def forward(self, x: torch.Tensor, relu: bool = False) -> torch.Tensor:
        if self.inplace and fused_norm.instance_norm_(x, self.eps, relu):
            return x
        out = self._normalize(x)
        return relu_(out) if relu else out

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.bfloat16:
            return F.group_norm(x, x.shape[1], eps=self.eps)
        grad = torch.is_grad_enabled()
        mean = x.mean((2, 3), keepdim=True)
        centred = x.sub_(mean) if self.inplace and not grad else x - mean
        rstd = (centred.square().mean((2, 3), keepdim=True) + self.eps).rsqrt()
        # Autograd keeps ``centred`` (for ``square``): then no in-place scaling.
        return centred * rstd if grad else centred.mul_(rstd)


class VanillaCNN(nn.Module):
    """Bias-free 5x5 convs with InstanceNorm and ReLU (none after the last layer).

    A 2x2 average pool follows each layer listed in ``pool_after``; the output is
    L2-normalised over channels. GIFT's extractor is ``channels=(16, 32, 32, 32)``,
    ``pool_after=(1,)`` (32-d map at 1/2 resolution); the paper's VCNN baseline has
    three pools and a 128-d map.

    Shape:
        - Input: (B, 3, H, W), normalised with :func:`normalize_image`, float32 or
          bfloat16 (the dtype the convolutions run in).
        - Output: (B, C, H / stride, W / stride) float32 with
          ``stride = 2 ** len(pool_after)``, channels-last in memory.
    """

    def __init__(
        self,
        channels: tuple[int, ...] = (16, 32, 32, 32),
        pool_after: tuple[int, ...] = (1,),
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for i, out_ch in enumerate(channels):
            layers.append(CastConv2d(in_ch, out_ch, 5, padding=2, bias=False))
            layers.append(InstanceNorm(inplace=True))
            if i < len(channels) - 1:
                layers.append(ReLU())
            if i in pool_after:
                layers.append(nn.AvgPool2d(2, 2))
            in_ch = out_ch
        self.layers = nn.Sequential(*layers)
        self.out_channels = in_ch
        self.stride = 2 ** len(pool_after)

    def read_images(self, images: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """The map of (B, H, W, 3) uint8 RGB images, computed in ``dtype``."""
        return self(normalize_image(images, dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        if (h // self.stride) * (w // self.stride) < 2:
            raise InputTooSmallError(
                f"a {w}x{h} px input is too small for a CNN of stride {self.stride}"
            )
        out = x.contiguous(memory_format=torch.channels_last)
        layers = list(self.layers)
        i = 0
        while i < len(layers):
            # An InstanceNorm and the ReLU after it run as one (fused) step.
            fuse = (
                isinstance(layers[i], InstanceNorm)
                and i + 1 < len(layers)
                and isinstance(layers[i + 1], ReLU)
            )
            out = layers[i](out, relu=True) if fuse else layers[i](out)
            i += 2 if fuse else 1
        return l2_normalize(out.float(), dim=1)


def normalize_image(images: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 RGB (B, H, W, 3) -> (B, 3, H, W) ``(x - 127) / 128`` in ``dtype``, channels-last.

    Exact in bfloat16 too: ``x - 127`` is an integer of at most 8 bits.
    """
    return ((images.permute(0, 3, 1, 2).float() - 127.0) / 128.0).to(dtype)


class GroupConv(nn.Module):
    """A 3x3 convolution over the (scale, rotation) grid of group features.

    Zero padding on the scale axis; on the rotation axis zero padding, or circular
    padding when the rotations cover the full circle (``cyclic``), which makes the
    layer exactly equivariant to cyclic rotation shifts.
    """

    def __init__(self, in_ch: int, out_ch: int, cyclic: bool) -> None:
        super().__init__()
        self.cyclic = cyclic
        self.conv = CastConv2d(in_ch, out_ch, 3, padding=(1, 0) if cyclic else 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.cyclic:
            x = F.pad(x, (1, 1, 0, 0), mode="circular")
        return self.conv(x)


class GroupCNNBranch(nn.Module):
    """Six group-conv layers: two residual blocks (1x1 shortcuts) and a plain block.

    Shape:
        - Input: (N, C_in, S, R) group features.
        - Output: (N, out_channels, S, R).
    """

    def __init__(
        self,
        in_ch: int = 32,
        width: int = 64,
        out_channels: int = 8,
        cyclic: bool = False,
    ) -> None:
        super().__init__()
        self.res1 = nn.ModuleList(
            [GroupConv(in_ch, width, cyclic), GroupConv(width, width, cyclic)]
        )
        self.short1 = CastConv2d(in_ch, width, 1)
        self.res2 = nn.ModuleList(
            [GroupConv(width, width, cyclic), GroupConv(width, width, cyclic)]
        )
        self.short2 = CastConv2d(width, width, 1)
        self.head = nn.ModuleList(
            [GroupConv(width, width, cyclic), GroupConv(width, out_channels, cyclic)]
        )
        # Channels-last weights and maps: oneDNN's NHWC kernels run these small (S, R)
        # grids about 1.5x as fast on a CPU (loading a state dict keeps the layout).
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        x = relu_(self.res1[1](relu_(self.res1[0](x))) + self.short1(x))
        x = relu_(self.res2[1](relu_(self.res2[0](x))) + self.short2(x))
        return self.head[1](relu_(self.head[0](x)))


class BilinearGroupEmbedder(nn.Module):
    """Two group CNNs whose outputs are bilinearly pooled over the group.

    The descriptor is the sum over group elements g of the outer products
    ``alpha_g beta_g^T`` (8 x 16 = 128 values, row-major), L2-normalised. With a
    ``centre_share`` s > 0 the window's centre feature (the backbone's own feature at the
    keypoint's group element: the first scale, the middle rotation), L2-normalised, comes
    first: ``[sqrt(s) * centre, sqrt(1 - s) * pooled]``, so that the cosine of two
    descriptors is s times their centre features' plus 1 - s times their embeddings'.

    Shape:
        - Input: (N, C, S, R) group features, float32 or bfloat16 (the dtype the group
          CNNs and the pooling run in).
        - Output: (N, alpha * beta) float32 unit-norm descriptors, (N, C + alpha * beta)
          with a centre share.
    """

    def __init__(
        self,
        in_ch: int = 32,
        alpha: int = 8,
        beta: int = 16,
        cyclic: bool = False,
        centre_share: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= centre_share < 1.0:
            raise ValueError(f"centre_share must be in [0, 1), got {centre_share}")
        self.alpha = GroupCNNBranch(in_ch, out_channels=alpha, cyclic=cyclic)
        self.beta = GroupCNNBranch(in_ch, out_channels=beta, cyclic=cyclic)
        self.centre_share = centre_share
        self.out_dim = alpha * beta + (in_ch if centre_share else 0)

    def forward(self, group_feats: torch.Tensor) -> torch.Tensor:
        a = self.alpha(group_feats).flatten(2)  # (N, alpha, G)
        b = self.beta(group_feats).flatten(2)  # (N, beta, G)
        pooled = l2_normalize(torch.bmm(a, b.transpose(1, 2)).flatten(1).float(), dim=1)
        if not self.centre_share:
            return pooled
        centre = l2_normalize(group_feats[:, :, 0, group_feats.shape[3] // 2].float(), dim=1)
        share = self.centre_share
        return torch.cat([share**0.5 * centre, (1.0 - share) ** 0.5 * pooled], dim=1)
