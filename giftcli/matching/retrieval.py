"""Retrieval pairs: each image with the K images most like it, by a global descriptor
aggregated from its own local descriptors (``gift pairs --retrieval K``).

The global descriptor is VLAD (Jegou et al. 2010; with intra-normalisation, Arandjelovic
and Zisserman 2013) over a codebook learned from the collection itself: k-means on a
sample of its local descriptors. Why this one: it needs no other trained model (NetVLAD's
network is trained for its own CNN features, not for gift's descriptors), so it works
alike for every descriptor gift writes, learned or SIFT, and the codebook fits the
collection it is used on; it costs one pass over the descriptors and a small k-means;
and its vectors compare by a dot product, so an exact search is one matrix product,
done here in blocks (ASMK's selective matching kernel retrieves better but needs an
inverted file and a larger codebook).

The search is exact: the collection's vectors against themselves, block by block, top
K per image. Its cost grows with the square of the number of images (a 4096-dim dot
product per pair of images), the rest (reading, the codebook's sample, VLAD) linearly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..io.features_file import iter_features
from ..io.h5_reading import list_h5_names
from ..runtime.errors import GiftError
from ..types import Pair


class RetrievalError(GiftError, ValueError):
    """A features file that retrieval cannot use; the message names it."""


CODEBOOK_SIZE = 32
"""Visual words of the codebook (VLAD has CODEBOOK_SIZE x descriptor dim dimensions)."""
SAMPLE_PER_IMAGE = 64
"""Local descriptors per image that the k-means learns from."""
SAMPLE_MAX = 100_000
"""At most this many descriptors in the k-means sample (images sampled beyond it)."""
KMEANS_ITERATIONS = 20
SEARCH_BLOCK = 2048
"""Images whose similarities to all are computed at once."""


def kmeans(points: np.ndarray, size: int, iterations: int = KMEANS_ITERATIONS, seed: int = 0):
    """``size`` (or fewer, with fewer distinct points) centres of ``points`` (N, D) by
    Lloyd's k-means from a k-means++ start; an empty cluster takes the point farthest
    from its centre."""
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(np.ascontiguousarray(points, np.float32))
    size = min(size, len(x))
    centres = [x[int(rng.integers(len(x)))]]
    nearest = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, size):  # k-means++: the next centre with probability ~ distance^2
        weights = nearest.double().numpy()
        if weights.sum() <= 0:
            break
        chosen = x[int(rng.choice(len(x), p=weights / weights.sum()))]
        centres.append(chosen)
        nearest = torch.minimum(nearest, ((x - chosen) ** 2).sum(1))
    c = torch.stack(centres)
    for _ in range(iterations):
        distances = (x * x).sum(1, keepdim=True) - 2 * x @ c.T + (c * c).sum(1)
        best, assign = distances.min(1)
        sums = torch.zeros_like(c).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=len(c)).float()
        empty = counts == 0
        c = sums / counts.clamp(min=1)[:, None]
        if empty.any():
            far = best.topk(int(empty.sum())).indices
            c[empty] = x[far]
    return c.numpy()


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """The VLAD vector (C x D,) of one image's (N, D) descriptors: per visual word the sum
    of the residuals of its descriptors, signed square root, each word's part
    L2-normalised, then the whole (zeros for an image without descriptors)."""
    c = torch.from_numpy(codebook)
    out = torch.zeros_like(c)
    if len(descriptors):
        x = torch.from_numpy(np.ascontiguousarray(descriptors, np.float32))
        assign = ((c * c).sum(1) - 2 * x @ c.T).argmin(1)
        out.index_add_(0, assign, x)
        out -= torch.bincount(assign, minlength=len(c)).float()[:, None] * c
        out = out.sign() * out.abs().sqrt()
        out = torch.nn.functional.normalize(out, dim=1)
        out = torch.nn.functional.normalize(out.flatten(), dim=0).reshape(out.shape)
    return out.flatten().numpy()


def nearest_neighbours(vectors: np.ndarray, k: int) -> np.ndarray:
    """(N, min(k, N - 1)) indices of each vector's most similar others (dot product),
    most similar first; exact, ``SEARCH_BLOCK`` rows at a time."""
    v = torch.from_numpy(np.ascontiguousarray(vectors, np.float32))
    k = min(k, len(v) - 1)
    out = []
    for start in range(0, len(v), SEARCH_BLOCK):
        similarity = v[start : start + SEARCH_BLOCK] @ v.T
        rows = torch.arange(len(similarity))
        similarity[rows, rows + start] = -torch.inf  # not itself
        out.append(similarity.topk(k, dim=1).indices)
    return torch.cat(out).numpy() if out else np.zeros((0, k), np.int64)


def global_descriptors(features: Path, names: list[str], seed: int = 0) -> np.ndarray:
    """(N, C x D) VLAD vectors of the images ``names`` of a features file, over a codebook
    learned from a sample of their descriptors (two passes over the file)."""
    rng = np.random.default_rng(seed)
    per_image = max(1, min(SAMPLE_PER_IMAGE, SAMPLE_MAX // max(1, len(names))))
    sample = []
    for _, f in iter_features(features, names):
        take = min(per_image, len(f.descriptors))
        sample.append(f.descriptors[rng.choice(len(f.descriptors), take, replace=False)])
    points = np.concatenate(sample) if sample else np.zeros((0, 0), np.float32)
    if len(points) == 0:
        raise RetrievalError(f"{features}: no descriptors to learn a codebook from")
    codebook = kmeans(points, CODEBOOK_SIZE, seed=seed)
    return np.stack([vlad(f.descriptors, codebook) for _, f in iter_features(features, names)])


def pairs_retrieval(features: Path, k: int, names: list[str] | None = None) -> list[Pair]:
    """Each image of a features file (or of ``names``) with its ``k`` most similar images
    (:func:`global_descriptors`, :func:`nearest_neighbours`), each image's pairs in order
    of similarity (an unordered pair twice when each image retrieves the other).

    Raises:
        ValueError: ``k`` < 1.
        RetrievalError: no descriptors in the file.
        H5FileError: an unreadable file.
    """
    if k < 1:
        raise ValueError(f"retrieval needs k >= 1, got {k}")
    names = list_h5_names(features) if names is None else names
    neighbours = nearest_neighbours(global_descriptors(features, names), k)
    return [(names[i], names[j]) for i, row in enumerate(neighbours) for j in row]
