"""The triplet terms of one training sample, per stage: raw group features aligned by the
pair's scale and rotation offsets (stage 1), and descriptors (stage 2 and ``vcnn``).

Each function returns ``(d_pos2, d_neg2, active)``, the squared anchor-positive and
anchor-negative distances of every triplet and whether it has a violator, for
:func:`giftcli.training.triplet_loss.triplet_loss`.
"""

from __future__ import annotations

import numpy as np
import torch

from ..model.descriptor_models import GIFTModel, VCNNModel, model_inputs
from ..model.group_features import group_features_from_warps
from ..model.group_sampling import GroupGrid, warp_group
from ..model.networks import VanillaCNN
from .samples import SampleConfig, TrainingSample, simulate_detections
from .triplet_loss import exclusion_mask, mine_violator, squared_distances

Mining = tuple[float, str, torch.Generator]
"""(margin, rule, generator) of the negative mining, see :func:`mine_violator`."""


def match_cells(sample: TrainingSample, device: torch.device) -> torch.Tensor:
    origin = sample.grid1[0]
    cells = (sample.points1 - origin) / sample.grid_step
    return torch.as_tensor(cells, dtype=torch.float32, device=device)


def stage1_terms(
    extractor: VanillaCNN,
    sample: TrainingSample,
    grid: GroupGrid,
    radius: float,
    mining: Mining,
    device: torch.device,
    dtype: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Triplet terms on raw group features, every group element aligned by the offsets."""
    n = len(sample.points0)
    warps0 = warp_group(sample.image0, sample.points0, grid)
    g0 = group_features_from_warps(extractor, warps0, device, dtype=dtype)
    points1 = np.concatenate([sample.points1, sample.grid1])
    warps1 = warp_group(sample.image1, points1, grid)
    g1 = group_features_from_warps(extractor, warps1, device, dtype=dtype)
    anchors_src, positives, candidates = g0.permute(0, 2, 3, 1), g1[:n], g1[n:]
    positives = positives.permute(0, 2, 3, 1)  # (N, S, R, C)
    candidates = candidates.permute(0, 2, 3, 1)  # (G, S, R, C)
    ns, nr = grid.num_scales, grid.num_rotations
    ds = torch.as_tensor(sample.scale_offset, device=device)[:, None, None]
    dr = torch.as_tensor(sample.rotation_offset, device=device)[:, None, None]
    s_src = torch.arange(ns, device=device)[None, :, None] + ds
    r_src = torch.arange(nr, device=device)[None, None, :] + dr
    valid = (s_src >= 0) & (s_src < ns)
    if grid.cyclic:
        r_src = r_src % nr
    else:
        valid = valid & (r_src >= 0) & (r_src < nr)
    idx = torch.arange(n, device=device)[:, None, None]
    anchors = anchors_src[idx, s_src.clamp(0, ns - 1), r_src.clamp(0, nr - 1)]  # (N, S, R, C)
    excluded = exclusion_mask(match_cells(sample, device), sample.grid_shape, radius)
    d_pos2_all = (anchors - positives).pow(2).sum(-1)  # (N, S, R)
    pos_terms, neg_terms, actives = [], [], []
    for s in range(ns):
        for r in range(nr):
            a, cand = anchors[:, s, r], candidates[:, s, r]
            d_pos2 = d_pos2_all[:, s, r]
            with torch.no_grad():
                d_neg2 = squared_distances(a, cand)
            sel, active = mine_violator(d_pos2.detach(), d_neg2, excluded, *mining)
            pos_terms.append(d_pos2)
            neg_terms.append((a - cand[sel]).pow(2).sum(-1))
            actives.append(active & valid[:, s, r])
    return torch.cat(pos_terms), torch.cat(neg_terms), torch.cat(actives)


def descriptor_terms(
    e0: torch.Tensor,
    e1: torch.Tensor,
    cand: torch.Tensor,
    embed_selected,
    sample: TrainingSample,
    radius: float,
    mining: Mining,
    device: torch.device,
):
    """Triplet terms on descriptors; ``embed_selected(index)`` gives negatives with grad."""
    d_pos2 = (e0 - e1).pow(2).sum(-1)
    excluded = exclusion_mask(match_cells(sample, device), sample.grid_shape, radius)
    d_neg2 = squared_distances(e0.detach(), cand)
    sel, active = mine_violator(d_pos2.detach(), d_neg2, excluded, *mining)
    neg = embed_selected(sel)
    return d_pos2, (e0 - neg).pow(2).sum(-1), active


def stage2_terms(
    model: GIFTModel,
    sample: TrainingSample,
    radius,
    mining,
    side_rng: np.random.Generator,
    config: SampleConfig,
    device,
):
    """Descriptor triplet terms on whole descriptors (keypoint patches and the image part
    included);
    ``detector`` windows are placed by simulated detections. Tuned backbone blocks
    (``tuned_blocks``) get gradients through the group features and the patches."""
    n = len(sample.points0)
    sizes0 = angles0 = sizes1 = angles1 = None
    if model.settings.window.mode != "fixed":
        det = simulate_detections(sample, config, side_rng)
        sizes0, angles0, sizes1, angles1 = det.sizes0, det.angles0, det.sizes1, det.angles1
    points1 = np.concatenate([sample.points1, sample.grid1])
    parts0 = model.read_parts(*model_inputs(sample.image0, sample.points0, sizes0, angles0))
    parts1 = model.read_parts(*model_inputs(sample.image1, points1, sizes1, angles1))
    with torch.no_grad():
        cand = model.join(parts1[n:])
    e0 = model.join(parts0)
    e1 = model.join(parts1[:n])
    return descriptor_terms(
        e0,
        e1,
        cand,
        lambda sel: model.join(parts1[n:][sel]),
        sample,
        radius,
        mining,
        device,
    )


def vcnn_terms(model: VCNNModel, sample: TrainingSample, radius, mining, device):
    n = len(sample.points0)
    e0 = model(*model_inputs(sample.image0, sample.points0))
    both = model(*model_inputs(sample.image1, np.concatenate([sample.points1, sample.grid1])))
    e1, cand = both[:n], both[n:]
    return descriptor_terms(
        e0, e1, cand.detach(), lambda sel: cand[sel], sample, radius, mining, device
    )
