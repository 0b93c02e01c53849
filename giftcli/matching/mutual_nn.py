"""Nearest neighbours of descriptors on L2 distance, in bounded memory: the mutual-NN
matcher and the one-way nearest neighbour of PCK.

The distance matrix is never held whole: it is computed in blocks of rows of at most
:data:`BLOCK_ELEMENTS` entries (:func:`distance_blocks`); the matcher keeps per row the
two smallest distances (for the ratio test) and per column a running minimum (for the
mutual check). Memory is therefore O(block + N0 + N1), whatever the number of keypoints.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

BLOCK_ELEMENTS = 1 << 22
"""Entries of the distance matrix computed at once (16 MiB of float32)."""


@dataclass(frozen=True)
class MatchConfig:
    """Mutual-NN settings: optional Lowe ratio and maximum L2 distance (None = off)."""

    ratio: float | None = None
    max_distance: float | None = None

    def __post_init__(self) -> None:
        if self.ratio is not None and not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.max_distance is not None and self.max_distance <= 0:
            raise ValueError(f"max distance must be > 0, got {self.max_distance}")

    def to_json(self) -> str:
        return json.dumps({"ratio": self.ratio, "max_distance": self.max_distance}, sort_keys=True)


def distance_blocks(
    d0: torch.Tensor, d1: torch.Tensor, block_elements: int = BLOCK_ELEMENTS
) -> Iterator[tuple[int, torch.Tensor]]:
    """``(start, block)``: the squared L2 distances of rows ``start ..`` of ``d0`` (N0, D)
    to every row of ``d1`` (N1 > 0, D), at most ``block_elements`` entries at a time."""
    sq1 = (d1 * d1).sum(1)
    rows = max(1, block_elements // len(d1))
    for start in range(0, len(d0), rows):
        block = d0[start : start + rows]
        dist2 = (block * block).sum(1, keepdim=True) + sq1[None] - 2.0 * block @ d1.T
        yield start, dist2.clamp_(min=0.0)


@torch.no_grad()
def nearest_neighbours(
    descriptors0: np.ndarray | torch.Tensor,
    descriptors1: np.ndarray | torch.Tensor,
    block_elements: int = BLOCK_ELEMENTS,
) -> np.ndarray:
    """(N0,) int64 index of each row of ``descriptors0``'s L2 nearest row in
    ``descriptors1`` (N1 > 0), one way (no mutual check)."""
    d0 = torch.as_tensor(descriptors0).to(torch.float32)
    d1 = torch.as_tensor(descriptors1).to(torch.float32)
    out = torch.empty(len(d0), dtype=torch.long)
    for start, dist2 in distance_blocks(d0, d1, block_elements):
        out[start : start + len(dist2)] = dist2.argmin(1)
    return out.numpy()


@torch.no_grad()
def mutual_nn_match(
    descriptors0: np.ndarray | torch.Tensor,
    descriptors1: np.ndarray | torch.Tensor,
    config: MatchConfig = MatchConfig(),
    device: torch.device | str = "cpu",
    block_elements: int = BLOCK_ELEMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Match each descriptor of image 0 to its mutual nearest neighbour in image 1.

    A pair (i, j) is kept when j is i's nearest neighbour and i is j's, and, when
    set, ``d(i, j) <= ratio * d(i, second nearest)`` and ``d(i, j) <= max_distance``.

    Shape:
        - descriptors0: (N0, D), descriptors1: (N1, D), any float dtype.
        - matches0: (N0,) int64, index into image 1 or -1; scores0: (N0,) float32.

    Returns:
        ``(matches0, scores0)``. The score of a match is ``1 - d^2 / 4``, which is
        hloc's ``(1 + cosine) / 2`` for unit descriptors; unmatched entries score 0.
        Empty inputs give well-formed empty / all -1 results.

    Raises:
        ValueError: the descriptor dimensions differ or an input is not 2-D.
    """
    d0 = torch.as_tensor(descriptors0).to(device=device, dtype=torch.float32)
    d1 = torch.as_tensor(descriptors1).to(device=device, dtype=torch.float32)
    if d0.ndim != 2 or d1.ndim != 2:
        raise ValueError(
            f"descriptors must be 2-D (N, D), got {tuple(d0.shape)}, {tuple(d1.shape)}"
        )
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(
            f"descriptor dimensions differ: {d0.shape[1]} vs {d1.shape[1]} "
            "(features from different descriptors?)"
        )
    n0, n1 = len(d0), len(d1)
    matches0 = np.full(n0, -1, np.int64)
    scores0 = np.zeros(n0, np.float32)
    if n0 == 0 or n1 == 0:
        return matches0, scores0

    nn01 = torch.empty(n0, dtype=torch.long, device=d0.device)
    best01 = torch.empty(n0, device=d0.device)
    second01 = torch.full((n0,), float("inf"), device=d0.device)
    best10 = torch.full((n1,), float("inf"), device=d0.device)
    nn10 = torch.zeros(n1, dtype=torch.long, device=d0.device)
    for start, dist2 in distance_blocks(d0, d1, block_elements):
        stop = start + len(dist2)
        values, index = dist2.topk(min(2, n1), dim=1, largest=False)
        nn01[start:stop] = index[:, 0]
        best01[start:stop] = values[:, 0]
        if n1 > 1:
            second01[start:stop] = values[:, 1]
        column_min, column_arg = dist2.min(0)
        better = column_min < best10
        best10 = torch.where(better, column_min, best10)
        nn10 = torch.where(better, column_arg + start, nn10)

    keep = nn10[nn01] == torch.arange(n0, device=d0.device)
    if config.ratio is not None:
        keep &= best01 <= (config.ratio**2) * second01
    if config.max_distance is not None:
        keep &= best01 <= config.max_distance**2
    keep_np = keep.cpu().numpy()
    matches0[keep_np] = nn01.cpu().numpy()[keep_np]
    scores0[keep_np] = (1.0 - best01 / 4.0).clamp(0.0, 1.0).cpu().numpy()[keep_np]
    return matches0, scores0
