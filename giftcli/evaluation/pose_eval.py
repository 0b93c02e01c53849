"""``gift pose-eval``: relative-pose accuracy of matched features on posed image sets.

Per pair: the rotation error (the angle of ``R_est R_gt^T``, the GIFT paper's Table 6
metric), the translation direction error (the angle between the estimated and true
``t_0to1``; no sign folding, the cheirality check fixes the sign), the number of
matches and of RANSAC inliers. A pair with fewer than 5 matches or a failed estimate
scores 180 degrees on both errors: failures are counted, never dropped and never 0.

Per sequence (and over all pairs): the mean and median errors, the fractions of
pairs with a rotation error under 5/10/20 degrees, and the pose AUC at 5/10/20
degrees of ``max(rotation error, translation error)`` (SuperGlue's metric).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..features.descriptors import LearnedDescriptor, SIFTDescriptor
from ..features.detectors import DoGDetector, GridDetector
from ..features.extraction import H5FeatureSink, extract_features, provenance
from ..io.hdf5 import read_attrs, read_features
from ..io.images import ImageError
from ..matching.match_pairs import (
    H5FeatureSource,
    H5MatchSink,
    check_same_features,
    match_pairs,
    match_provenance,
    read_pair_matches,
    validate_match_input,
)
from ..matching.mutual_nn import MatchConfig
from ..matching.pairs import Pair, pairs_exhaustive, pairs_sequential, read_pairs, write_pairs
from ..runtime.atomic import atomic_write_text
from ..sfm.relative_pose import DEFAULT_THRESHOLD_PX, estimate_relative_pose
from .ground_truth import (
    GroundTruthError,
    PosedImage,
    find_sequences,
    load_ground_truth,
    relative_pose,
)

logger = logging.getLogger("giftcli")

THRESHOLDS_DEG = (5, 10, 20)
FAILED_DEG = 180.0
PAIR_MODES = ("all", "consecutive")


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """Angle in degrees of the rotation ``R_est @ R_gt.T``."""
    cos = (np.trace(np.asarray(R_est) @ np.asarray(R_gt).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error_deg(t_gt: np.ndarray, t_est: np.ndarray) -> float:
    """Angle in degrees between two translation directions (NaN if ``t_gt`` is ~0)."""
    t_gt, t_est = np.asarray(t_gt, np.float64), np.asarray(t_est, np.float64)
    norms = np.linalg.norm(t_gt) * np.linalg.norm(t_est)
    if norms < 1e-12:
        return math.nan
    return float(np.degrees(np.arccos(np.clip(t_gt @ t_est / norms, -1.0, 1.0))))


def pose_auc(errors: np.ndarray, thresholds: tuple[float, ...] = THRESHOLDS_DEG) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1]."""
    errors = np.sort(np.asarray(errors, np.float64))
    if errors.size == 0:
        return [math.nan for _ in thresholds]
    recall = np.arange(1, len(errors) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


@dataclass
class PairResult:
    """The evaluation of one image pair."""

    sequence: str
    name0: str
    name1: str
    num_matches: int
    num_inliers: int
    err_R_deg: float
    err_t_deg: float
    success: bool

    @property
    def pose_error_deg(self) -> float:
        """``max(err_R, err_t)``; the rotation error alone when ``t`` is undefined."""
        return self.err_R_deg if math.isnan(self.err_t_deg) else max(self.err_R_deg, self.err_t_deg)


def evaluate_pair(
    sequence: str,
    image0: PosedImage,
    image1: PosedImage,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    estimator: str = "pycolmap",
) -> PairResult:
    """Estimate the pose of one pair from its matched keypoints (M, 2) and score it."""
    estimate = estimate_relative_pose(
        keypoints0, keypoints1, image0.to_pycolmap(), image1.to_pycolmap(), threshold_px, estimator
    )
    if not estimate.success:
        return PairResult(
            sequence, image0.name, image1.name, len(keypoints0), 0, FAILED_DEG, FAILED_DEG, False
        )
    R_gt, t_gt = relative_pose(image0, image1)
    return PairResult(
        sequence,
        image0.name,
        image1.name,
        len(keypoints0),
        estimate.num_inliers,
        rotation_error_deg(R_gt, estimate.R_0to1),
        translation_error_deg(t_gt, estimate.t_0to1),
        True,
    )


def evaluate_matches(
    sequence: str,
    cameras: dict[str, PosedImage],
    features: Path,
    matches: Path,
    pairs: list[Pair],
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    estimator: str = "pycolmap",
) -> list[PairResult]:
    """Evaluate every pair from a features file and a matches file.

    Raises:
        MatchInputError: a pair is missing from ``matches`` or has bad indices.
    """
    keypoints = {n: read_features(features, n).keypoints for n in {n for p in pairs for n in p}}
    results = []
    for n0, n1 in pairs:
        idx, _ = read_pair_matches(matches, n0, n1, (len(keypoints[n0]), len(keypoints[n1])))
        results.append(
            evaluate_pair(
                sequence,
                cameras[n0],
                cameras[n1],
                keypoints[n0][idx[:, 0]],
                keypoints[n1][idx[:, 1]],
                threshold_px,
                estimator,
            )
        )
    return results


def make_pairs(names: list[str], mode: str | Path) -> list[Pair]:
    """``all`` pairs, ``consecutive`` ones (in name order), or those of a pairs file."""
    if mode == "all":
        return pairs_exhaustive(names)
    if mode == "consecutive":
        return pairs_sequential(names, 1)
    return read_pairs(Path(mode))


def summarize(results: list[PairResult]) -> dict:
    """Aggregate metrics of a list of pair results (see module doc); NaN when empty."""
    err_R = np.array([r.err_R_deg for r in results], np.float64)
    err_t = np.array([r.err_t_deg for r in results], np.float64)
    pose = np.array([r.pose_error_deg for r in results], np.float64)

    def stat(f, values):
        values = values[~np.isnan(values)]
        return float(f(values)) if values.size else math.nan

    summary = {
        "num_pairs": len(results),
        "num_failed": sum(not r.success for r in results),
        "mean_err_R_deg": stat(np.mean, err_R),
        "median_err_R_deg": stat(np.median, err_R),
        "median_err_t_deg": stat(np.median, err_t),
        "mean_inliers": stat(np.mean, np.array([r.num_inliers for r in results], np.float64)),
    }
    for t in THRESHOLDS_DEG:
        summary[f"frac_err_R_under_{t}deg"] = stat(lambda v, t=t: np.mean(v < t), err_R)
    for t, auc in zip(THRESHOLDS_DEG, pose_auc(pose), strict=True):
        summary[f"auc_{t}deg"] = auc
    return summary


TABLE_ROWS = (
    ("pairs", "num_pairs", "{:.0f}"),
    ("failed (<5 matches / no pose)", "num_failed", "{:.0f}"),
    ("mean rotation error (deg)", "mean_err_R_deg", "{:.3f}"),
    ("median rotation error (deg)", "median_err_R_deg", "{:.3f}"),
    ("median translation error (deg)", "median_err_t_deg", "{:.3f}"),
    ("mean inliers", "mean_inliers", "{:.1f}"),
    *((f"rotation error < {t} deg", f"frac_err_R_under_{t}deg", "{:.1%}") for t in THRESHOLDS_DEG),
    *((f"pose AUC@{t} deg", f"auc_{t}deg", "{:.1%}") for t in THRESHOLDS_DEG),
)


def format_table(
    columns: dict[str, dict], rows: tuple[tuple[str, str, str], ...] = TABLE_ROWS
) -> str:
    """A plain-text table: one row per ``(label, summary key, format)``, one column per summary."""

    def cell(fmt: str, value) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "-"
        return fmt.format(value)

    head = ["metric", *columns]
    body = [[label, *(cell(fmt, s.get(key)) for s in columns.values())] for label, key, fmt in rows]
    widths = [max(len(row[i]) for row in [head, *body]) for i in range(len(head))]

    def line(row):
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(head), rule, *(line(r) for r in body)])


def _json_value(value):
    return None if isinstance(value, float) and math.isnan(value) else value


def write_results(
    output_dir: Path, results: list[PairResult], summaries: dict[str, dict], settings: dict
) -> tuple[Path, Path]:
    """Write ``pose_pairs.csv`` and ``pose_summary.json`` (NaN as null) atomically.

    Returns:
        The two paths.
    """
    output_dir = Path(output_dir)
    fields = [*PairResult.__dataclass_fields__, "pose_error_deg"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in results:
        writer.writerow({**asdict(r), "pose_error_deg": r.pose_error_deg})
    csv_path = output_dir / "pose_pairs.csv"
    atomic_write_text(csv_path, buffer.getvalue())
    doc = {
        "settings": settings,
        "summaries": {k: {m: _json_value(v) for m, v in s.items()} for k, s in summaries.items()},
        "pairs": [
            {
                k: _json_value(v)
                for k, v in {**asdict(r), "pose_error_deg": r.pose_error_deg}.items()
            }
            for r in results
        ],
    }
    json_path = output_dir / "pose_summary.json"
    atomic_write_text(json_path, json.dumps(doc, indent=2) + "\n")
    return csv_path, json_path


@dataclass
class Extractor:
    """How pose-eval makes features it is not given: detector, descriptor, resizing."""

    detector: DoGDetector | GridDetector
    descriptor: LearnedDescriptor | SIFTDescriptor
    resize_max: int | None = None

    def run(
        self,
        image_dir: Path,
        output: Path,
        image_list: Path,
        progress: bool = False,
        overwrite: bool = False,
    ) -> None:
        """Extract the listed images into an hloc features file (resuming it).

        Raises:
            ImageError: an image could not be read.
        """
        attrs = provenance(self.detector, self.descriptor, self.resize_max)
        report = extract_features(
            image_dir,
            H5FeatureSink(output, attrs, overwrite=overwrite),
            self.detector,
            self.descriptor,
            self.resize_max,
            image_list,
            progress,
        )
        if report.failed:
            raise ImageError("; ".join(report.failed.values()))


def evaluate_sequence(
    sequence: Path,
    work_dir: Path,
    extractor: Extractor | None,
    match_config: MatchConfig,
    pairs: str | Path = "all",
    estimator: str = "pycolmap",
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    features: Path | None = None,
    matches: Path | None = None,
    expected_descriptor: str | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
    overwrite: bool = False,
) -> list[PairResult]:
    """Extract (unless ``features``), match (unless ``matches``) and evaluate a sequence.

    Features and matches made here go to ``work_dir`` (``images.txt``, ``pairs.txt``,
    ``features-<descriptor>.h5``, ``matches-<descriptor>.h5``) and are reused, or
    resumed, by a rerun (remade with ``overwrite``).

    Raises:
        GroundTruthError, MatchInputError, PairsError: unusable input.
    """
    image_dir, cameras = load_ground_truth(sequence)
    names = sorted(cameras)
    absent = [n for n in names if not (image_dir / n).is_file()]
    if absent:
        raise GroundTruthError(
            f"{sequence}: ground truth for images not in {image_dir}: {', '.join(absent[:10])}"
        )
    pair_list = make_pairs(names, pairs)
    unknown = sorted({n for p in pair_list for n in p} - set(cameras))
    if unknown:
        raise GroundTruthError(
            f"{pairs}: images without ground truth in {sequence}: {', '.join(unknown[:10])}"
        )
    work_dir = Path(work_dir)
    write_pairs(work_dir / "pairs.txt", pair_list)
    if features is None:
        if extractor is None:
            raise ValueError("no features given and nothing to extract them with")
        atomic_write_text(work_dir / "images.txt", "".join(f"{n}\n" for n in names))
        features = work_dir / f"features-{extractor.descriptor.name}.h5"
        extractor.run(image_dir, features, work_dir / "images.txt", progress, overwrite)
    source = H5FeatureSource(features)
    validate_match_input(source, pair_list, str(work_dir / "pairs.txt"), expected_descriptor)
    if matches is None:
        matches = work_dir / f"matches-{source.attrs.get('descriptor', 'features')}.h5"
        sink = H5MatchSink(matches, match_provenance(source.attrs, match_config), overwrite)
        match_pairs(source, pair_list, [sink], match_config, device, progress)
    else:
        check_same_features(read_attrs(matches), source.attrs, matches)
    return evaluate_matches(
        sequence.name, cameras, features, matches, pair_list, threshold_px, estimator
    )


def evaluate_dataset(
    dataset: Path,
    output_dir: Path,
    extractor: Extractor | None,
    match_config: MatchConfig,
    pairs: str | Path = "all",
    estimator: str = "pycolmap",
    threshold_px: float = DEFAULT_THRESHOLD_PX,
    features: Path | None = None,
    matches: Path | None = None,
    expected_descriptor: str | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
    overwrite: bool = False,
) -> tuple[list[PairResult], dict[str, dict]]:
    """Evaluate a sequence, or every sequence of a dataset folder; writes the results.

    Each sequence works in ``output_dir/<sequence name>`` (``output_dir`` itself for a
    single sequence); the CSV and JSON go to ``output_dir`` (:func:`write_results`).

    Returns:
        ``(pair results, {sequence name: summary})``, plus an ``all`` summary over
        every pair when there are several sequences.

    Raises:
        GroundTruthError: no sequence, or ``features``/``matches`` for several.
    """
    sequences = find_sequences(dataset)
    if (features or matches) and len(sequences) > 1:
        raise GroundTruthError(
            f"{dataset}: --features/--matches name one sequence's files, "
            f"but it holds {len(sequences)} sequences"
        )
    results: list[PairResult] = []
    summaries: dict[str, dict] = {}
    for sequence in sequences:
        work = Path(output_dir) / sequence.name if len(sequences) > 1 else Path(output_dir)
        found = evaluate_sequence(
            sequence,
            work,
            extractor,
            match_config,
            pairs,
            estimator,
            threshold_px,
            features,
            matches,
            expected_descriptor,
            device,
            progress,
            overwrite,
        )
        summaries[sequence.name] = summarize(found)
        results.extend(found)
    if len(sequences) > 1:
        summaries["all"] = summarize(results)
    settings = {
        "dataset": str(dataset),
        "pairs": str(pairs),
        "estimator": estimator,
        "threshold_px": threshold_px,
        "matcher": json.loads(match_config.to_json()),
        "descriptor": read_attrs(features).get("descriptor")
        if features
        else extractor.descriptor.name,
    }
    write_results(output_dir, results, summaries, settings)
    return results, summaries
