"""PCK, the paper's correspondence metric, on pairs with ground-truth homographies.

Protocol (the authors' ``evaluate_homography_original``): detect keypoints once per
image; keep the keypoints of image 0 whose ``H_0to1`` projection lands inside image 1
and those of image 1 whose ``H_0to1^-1`` projection lands inside image 0; describe the
kept keypoints with every descriptor; match each kept keypoint of image 0 to its single
L2 nearest neighbour among the kept ones of image 1 (no mutual check, no ratio test).
The match is correct when that neighbour lies within ``t`` px of the projected
keypoint. The same is done from image 1 to image 0 and the pair's PCK@t is the mean of
the two directions' correct fractions. A split's PCK is the mean over its pairs.

A pair where either image has no kept keypoint cannot be scored: it is listed in the
summary (``unscored``) and left out of the means, never counted as 0 or 1.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import asdict, dataclass, field

import numpy as np

from ..data.homography_pairs import HPATCHES_MAX_SIDE, HomographyPair, adjust_homography
from ..data.synthetic_views import SPLITS, project_points
from ..io.images import read_image, resize_max
from ..matching.mutual_nn import nearest_neighbours
from ..model.registry import DESCRIPTORS
from ..runtime.progress import progress_bar
from ..types import Descriptor, Detector, Features

THRESHOLDS = (1, 2, 5)
"""PCK thresholds in px: the paper reports PCK@5, the authors' code also @2 and @1."""


def detect_and_describe(
    image: np.ndarray, detector: Detector, descriptors: list[Descriptor]
) -> dict[str, Features]:
    """Detect once and describe the same keypoints with every descriptor (by name).

    Raises:
        ValueError: a descriptor returned the wrong number of rows or non-finite values.
    """
    keypoints = detector.detect(image)
    size = (image.shape[1], image.shape[0])
    out = {}
    for d in descriptors:
        desc = np.asarray(d.describe(image, keypoints), np.float32)
        if desc.ndim != 2 or len(desc) != len(keypoints):
            raise ValueError(
                f"descriptor {d.name!r} returned shape {desc.shape} for {len(keypoints)} keypoints"
            )
        if not np.isfinite(desc).all():
            raise ValueError(f"descriptor {d.name!r} returned non-finite values")
        out[d.name] = Features(keypoints.xy, desc, keypoints.scores, size)
    return out


def inside_image(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) mask of points inside a (W, H) image's pixel area ``[-0.5, W - 0.5)``."""
    w, h = size
    x, y = xy[:, 0], xy[:, 1]
    return (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)


@dataclass
class PairScore:
    """One pair's result for one descriptor.

    ``num_valid`` counts the kept keypoints (those projecting inside the other image);
    ``correct0to1[i]`` / ``correct1to0[i]`` the correct matches at ``thresholds[i]``.
    """

    num_keypoints: tuple[int, int]
    num_valid: tuple[int, int]
    correct0to1: tuple[int, ...]
    correct1to0: tuple[int, ...]

    @property
    def scored(self) -> bool:
        return min(self.num_valid) > 0

    def pck(self, thresholds: tuple[float, ...]) -> dict[str, float] | None:
        """``{"pck@t": mean of both directions' correct fractions}``, None when unscored."""
        if not self.scored:
            return None
        n0, n1 = self.num_valid
        return {
            f"pck@{t:g}": (c01 / n0 + c10 / n1) / 2
            for t, c01, c10 in zip(thresholds, self.correct0to1, self.correct1to0, strict=True)
        }


def _correct_counts(
    xy0: np.ndarray,
    desc0: np.ndarray,
    xy1: np.ndarray,
    desc1: np.ndarray,
    H_0to1: np.ndarray,
    thresholds: tuple[float, ...],
) -> tuple[int, ...]:
    """Matches from 0 to 1 within each threshold of the projected keypoint."""
    if len(xy0) == 0 or len(xy1) == 0:
        return tuple(0 for _ in thresholds)
    pred = xy1[nearest_neighbours(desc0, desc1)]
    err = np.linalg.norm(pred - project_points(H_0to1, xy0), axis=1)
    return tuple(int((err < t).sum()) for t in thresholds)


def score_pair(
    image0: dict[str, Features],
    image1: dict[str, Features],
    H_0to1: np.ndarray,
    thresholds: tuple[float, ...] = THRESHOLDS,
) -> dict[str, PairScore]:
    """PCK counts of every descriptor the two images were described with
    (:func:`detect_and_describe`: the same keypoints for every descriptor)."""
    H_0to1 = np.asarray(H_0to1, np.float64)
    first0, first1 = next(iter(image0.values())), next(iter(image1.values()))
    xy0 = first0.keypoints.astype(np.float64)
    xy1 = first1.keypoints.astype(np.float64)
    H_1to0 = np.linalg.inv(H_0to1)
    keep0 = inside_image(project_points(H_0to1, xy0), first1.image_size)
    keep1 = inside_image(project_points(H_1to0, xy1), first0.image_size)
    out = {}
    for name, features0 in image0.items():
        d0, d1 = features0.descriptors[keep0], image1[name].descriptors[keep1]
        out[name] = PairScore(
            (len(xy0), len(xy1)),
            (int(keep0.sum()), int(keep1.sum())),
            _correct_counts(xy0[keep0], d0, xy1[keep1], d1, H_0to1, thresholds),
            _correct_counts(xy1[keep1], d1, xy0[keep0], d0, H_1to0, thresholds),
        )
    return out


def mean_pck(scores: list[PairScore], thresholds: tuple[float, ...]) -> dict:
    """Mean PCK over the scored pairs, with the counts; ``pck@t`` is None if none scored."""
    values = [s.pck(thresholds) for s in scores]
    scored = [v for v in values if v is not None]
    out: dict = {
        f"pck@{t:g}": (float(np.mean([v[f"pck@{t:g}"] for v in scored])) if scored else None)
        for t in thresholds
    }
    out.update(pairs=len(scores), scored=len(scored))
    return out


@dataclass
class PairRecord:
    """One (pair, descriptor) result of an evaluation."""

    pair: str
    split: str
    descriptor: str
    score: PairScore


@dataclass
class PCKReport:
    """Per-pair results of :func:`evaluate_pck`, with summaries and renderings.

    ``unavailable`` maps descriptors that could not run (e.g. missing weights) to the
    reason; they appear in the table and JSON as such.
    """

    thresholds: tuple[float, ...]
    descriptors: list[str]
    records: list[PairRecord] = field(default_factory=list)
    config: dict = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)

    def splits(self) -> list[str]:
        """Split names in the paper's order (illum, view, es, er), then the others sorted."""
        names = set(r.split for r in self.records)
        return sorted(names, key=lambda s: (SPLITS.index(s) if s in SPLITS else len(SPLITS), s))

    def summary(self) -> dict[str, dict[str, dict]]:
        """``{descriptor: {split: {"pck@5": float | None, ..., "pairs", "scored",
        "unscored": [names]}, "all": {...}}}``; PCK values are fractions in [0, 1]."""
        out: dict[str, dict[str, dict]] = {}
        for name in self.descriptors:
            mine = [r for r in self.records if r.descriptor == name]
            groups = {s: [r for r in mine if r.split == s] for s in self.splits()}
            groups["all"] = mine
            out[name] = {}
            for split, recs in groups.items():
                entry = mean_pck([r.score for r in recs], self.thresholds)
                entry["unscored"] = [r.pair for r in recs if not r.score.scored]
                out[name][split] = entry
        return out

    def to_markdown(self) -> str:
        """A table like the paper's: rows are splits, columns descriptors, PCK in %."""
        ts = sorted(self.thresholds, reverse=True)
        summary = self.summary()
        names = sorted(
            {*self.descriptors, *self.unavailable},
            key=lambda n: (DESCRIPTORS.index(n) if n in DESCRIPTORS else len(DESCRIPTORS), n),
        )

        def cell(name: str, split: str) -> str:
            if name in self.unavailable:
                return "not run"
            entry = summary[name][split]
            values = [entry[f"pck@{t:g}"] for t in ts]
            return " / ".join("n/a" if v is None else f"{100 * v:.1f}" for v in values)

        lines = [
            f"PCK {' / '.join(f'@{t:g}' for t in ts)} (%), one-way nearest neighbour, "
            "both directions averaged",
            "",
            "| split | pairs | " + " | ".join(names) + " |",
            "|---|---:|" + "---:|" * len(names),
        ]
        # keypoints are shared, so every descriptor has the same pair counts
        counts = summary[self.descriptors[0]] if self.descriptors else {}
        for split, entry in counts.items():
            pairs = str(entry["scored"])
            if entry["scored"] != entry["pairs"]:
                pairs += f" of {entry['pairs']}"
            label = "**all**" if split == "all" else split
            lines.append(
                f"| {label} | {pairs} | " + " | ".join(cell(n, split) for n in names) + " |"
            )
        notes = [f"{n}: not run: {reason}" for n, reason in self.unavailable.items()]
        unscored = counts["all"]["unscored"] if counts else []
        if unscored:
            more = " ..." if len(unscored) > 10 else ""
            notes.insert(
                0,
                f"{len(unscored)} pair(s) without keypoints inside the other image, not scored: "
                + ", ".join(unscored[:10])
                + more,
            )
        if notes:
            lines += ["", *(f"- {n}" for n in notes)]
        return "\n".join(lines) + "\n"

    def to_json(self) -> str:
        """Config, summary and every per-pair record (no NaN: unscored values are null)."""
        return (
            json.dumps(
                {
                    "thresholds": list(self.thresholds),
                    "config": self.config,
                    "unavailable": self.unavailable,
                    "summary": self.summary(),
                    "pairs": [
                        {
                            "pair": r.pair,
                            "split": r.split,
                            "descriptor": r.descriptor,
                            **asdict(r.score),
                            "pck": r.score.pck(self.thresholds),
                        }
                        for r in self.records
                    ],
                },
                indent=2,
                allow_nan=False,
            )
            + "\n"
        )


def evaluate_pck(
    pairs: list[HomographyPair],
    detector: Detector,
    descriptors: list[Descriptor],
    thresholds: tuple[float, ...] = THRESHOLDS,
    progress: bool = False,
    max_side: int | None = HPATCHES_MAX_SIDE,
) -> PCKReport:
    """PCK of each descriptor on every pair, all at the same detected keypoints.

    Images are read downscaled to ``max_side`` (the authors' 480) with the homographies
    adjusted. An image shared by consecutive pairs (HPatches' ``1.ppm``) is detected and
    described once.

    Raises:
        ImageError: an image cannot be read (the message names it).
        ValueError: a descriptor returned malformed or non-finite values.
    """
    thresholds = tuple(thresholds)
    report = PCKReport(
        thresholds,
        [d.name for d in descriptors],
        config={"detector": detector.config(), "max_side": max_side},
    )
    cache: OrderedDict = OrderedDict()

    def described(path) -> tuple[dict[str, Features], np.ndarray]:
        if path not in cache:
            image, scale = resize_max(read_image(path), max_side)
            cache[path] = (detect_and_describe(image, detector, descriptors), scale)
            if len(cache) > 2:
                cache.popitem(last=False)
        return cache[path]

    with progress_bar(pairs, "pck", progress) as bar:
        for pair in bar:
            f0, scale0 = described(pair.image0)
            f1, scale1 = described(pair.image1)
            H = adjust_homography(pair.H_0to1, scale0, scale1)
            for name, score in score_pair(f0, f1, H, thresholds).items():
                report.records.append(PairRecord(pair.name, pair.split, name, score))
    return report
