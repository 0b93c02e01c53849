"""Squared-distance triplet loss with the authors' semi-hard negative mining.

Negatives come from a regular grid of candidates over image 1. Candidates within
the exclusion radius of the true match are skipped; among the remaining ones that
violate the margin (``d_neg^2 < d_pos^2 + margin``) one is taken: the *last in raster
order*, as the reference CUDA kernel does (``"last"``), or a uniformly random one
(``"random"``, our default: the raster rule keeps picking the bottom-right cells, which
after a homography are mostly background fill, and on our short CPU runs it made the
group CNNs worse than untrained ones, see docs/model.md). Unlike the reference, an
anchor with no violator is simply inactive (the reference fell back to cell 0, which
could be a near-positive). The loss sums the active triplets' terms and divides by the
number of non-zero terms plus one (the reference's normalisation, which stays finite
when no term is non-zero).
"""

from __future__ import annotations

import torch

MARGIN = 0.5


def exclusion_mask(
    match_cells: torch.Tensor, grid_shape: tuple[int, int], radius_cells: float
) -> torch.Tensor:
    """(N, 2) true-match positions in grid cells (x=col, y=row) -> (N, G) excluded mask."""
    rows, cols = grid_shape
    yy, xx = torch.meshgrid(
        torch.arange(rows, device=match_cells.device),
        torch.arange(cols, device=match_cells.device),
        indexing="ij",
    )
    cells = torch.stack([xx.reshape(-1), yy.reshape(-1)], 1).float()  # raster order
    d2 = ((match_cells[:, None, :] - cells[None]) ** 2).sum(-1)
    return d2 < radius_cells**2


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, C) x (G, C) -> (N, G) squared L2 distances."""
    return (a.pow(2).sum(1, keepdim=True) + b.pow(2).sum(1)[None] - 2.0 * a @ b.T).clamp_min(0)


MINING_RULES = ("random", "last")


@torch.no_grad()
def mine_violator(
    d_pos2: torch.Tensor,
    d_neg2: torch.Tensor,
    excluded: torch.Tensor,
    margin: float = MARGIN,
    rule: str = "random",
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick, per anchor, one margin-violating candidate outside the exclusion zone.

    Args:
        d_pos2: (N,) squared anchor-positive distances.
        d_neg2: (N, G) squared anchor-candidate distances.
        excluded: (N, G) candidates too close to the true match.
        rule: ``"last"`` (in raster order, the reference) or ``"random"``.
        generator: the random source of ``"random"`` (CPU), for reproducible runs.

    Returns:
        ``(index (N,), active (N,) bool)``; inactive anchors have no violator.
    """
    if rule not in MINING_RULES:
        raise ValueError(f"unknown mining rule {rule!r}; choose from {list(MINING_RULES)}")
    violating = (d_neg2 < d_pos2[:, None] + margin) & ~excluded
    if rule == "last":
        keys = torch.arange(d_neg2.shape[1], device=d_neg2.device, dtype=d_neg2.dtype)[None]
        keys = keys.expand_as(d_neg2)
    else:
        keys = torch.rand(d_neg2.shape, generator=generator).to(d_neg2.device)
    keys = torch.where(violating, keys, torch.full_like(keys, -1.0))
    return keys.argmax(dim=1), violating.any(dim=1)


def triplet_loss(
    d_pos2: torch.Tensor, d_neg2: torch.Tensor, active: torch.Tensor, margin: float = MARGIN
) -> tuple[torch.Tensor, int]:
    """``max(0, d_pos^2 - d_neg^2 + margin)`` summed over active triplets / (#nonzero + 1).

    Returns:
        ``(loss, number of non-zero terms)``.
    """
    terms = torch.relu(d_pos2 - d_neg2 + margin) * active
    nonzero = int((terms > 1e-6).sum())
    return terms.sum() / (nonzero + 1), nonzero
