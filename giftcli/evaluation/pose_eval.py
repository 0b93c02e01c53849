"""``gift pose-eval``: relative-pose accuracy of matched features on posed image sets.

Each pair's essential matrix is estimated from its matches (:mod:`giftcli.sfm.relative_pose`)
and scored against the ground truth (:mod:`giftcli.evaluation.ground_truth`); the metrics
are those of :mod:`giftcli.evaluation.pose_metrics`. Features and matches that are not
given are made with the pipeline's own steps, :func:`giftcli.features.extraction.extract`
and :func:`giftcli.matching.match_pairs.match`.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..features.extraction import extract
from ..features.presets import ExtractSettings
from ..io.features_file import H5FeatureSource, read_features
from ..io.h5_reading import read_attrs
from ..io.images import ImageError, resized_size
from ..io.match_input import check_same_features, validate_match_input
from ..io.matches_file import read_pair_matches
from ..matching.match_pairs import match
from ..matching.mutual_nn import MatchConfig
from ..matching.pairs import pairs_exhaustive, pairs_sequential, read_pairs, write_pairs
from ..runtime.atomic import atomic_write_text
from ..sfm.relative_pose import (
    DEFAULT_ESTIMATOR,
    DEFAULT_THRESHOLD_PX,
    ESTIMATORS,
    estimate_relative_pose,
)
from ..types import Pair
from .ground_truth import (
    GroundTruthError,
    PosedImage,
    cam1_from_cam0,
    find_sequences,
    load_ground_truth,
)
from .pose_metrics import (
    FAILED_DEG,
    PairResult,
    rotation_error_deg,
    summarize,
    translation_error_deg,
)

logger = logging.getLogger("giftcli")

PAIR_MODES = ("all", "consecutive")


@dataclass(frozen=True)
class PoseEvalConfig:
    """How ``gift pose-eval`` evaluates: the pairs, the estimator, and how it makes the
    features and matches it is not given.

    Args:
        pairs: ``all``, ``consecutive`` (in name order), or a pairs file.
        estimator: one of :data:`giftcli.sfm.relative_pose.ESTIMATORS`.
        threshold_px: the RANSAC threshold of the pose estimate, in pixels of the images
            as they were described (features extracted at ``resize_max`` 640 from a
            3072 px image: 4.8 px of the original, where the keypoints are).
        matcher: the mutual-NN settings.
        extraction: the features to make when none are given.
        weights: a weights folder for the learned descriptors (default: the shipped one).
        expected_descriptor: refuse given features made with another descriptor.
        device, precision: where and in which precision extraction and matching run.
    """

    pairs: str | Path = "all"
    estimator: str = DEFAULT_ESTIMATOR
    threshold_px: float = DEFAULT_THRESHOLD_PX
    matcher: MatchConfig = MatchConfig()
    extraction: ExtractSettings = ExtractSettings()
    weights: Path | None = None
    expected_descriptor: str | None = None
    device: str = "auto"
    precision: str = "auto"

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {self.estimator!r}; choose from {ESTIMATORS}")


def described_scale(image: PosedImage, resize_max: int) -> float:
    """Original pixels per pixel of ``image`` as described at ``resize_max`` (>= 1)."""
    w, h = resized_size(image.width, image.height, resize_max)
    return max(image.width / w, image.height / h)


def evaluate_pair(
    sequence: str,
    image0: PosedImage,
    image1: PosedImage,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    config: PoseEvalConfig,
    resize_max: int = 0,
) -> PairResult:
    """Estimate the pose of one pair from its matched keypoints (M, 2), in original
    pixels, and score it; ``resize_max``: the longer side the features were extracted at
    (0: full size), which scales the threshold."""
    scale = (described_scale(image0, resize_max) + described_scale(image1, resize_max)) / 2
    estimate = estimate_relative_pose(
        keypoints0,
        keypoints1,
        image0.to_pycolmap(),
        image1.to_pycolmap(),
        config.threshold_px * scale,
        config.estimator,
    )
    if not estimate.success:
        return PairResult(
            sequence, image0.name, image1.name, len(keypoints0), 0, FAILED_DEG, FAILED_DEG, False
        )
    R_gt, t_gt = cam1_from_cam0(image0, image1)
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
    config: PoseEvalConfig,
) -> list[PairResult]:
    """Evaluate every pair from a features file and a matches file.

    Raises:
        MatchInputError: a pair is missing from ``matches``, or its matches do not fit
            the features (indices, lengths, keypoints digests).
        FeaturesError: an image's features are unusable.
    """
    keypoints = {n: read_features(features, n).keypoints for n in {n for p in pairs for n in p}}
    resize_max = int(read_attrs(features).get("resize_max", 0))
    matched = []
    for n0, n1 in pairs:
        idx, _ = read_pair_matches(matches, n0, n1, (keypoints[n0], keypoints[n1]))
        matched.append((n0, n1, keypoints[n0][idx[:, 0]], keypoints[n1][idx[:, 1]]))

    def evaluate(item: tuple[str, str, np.ndarray, np.ndarray]) -> PairResult:
        n0, n1, k0, k1 = item
        return evaluate_pair(sequence, cameras[n0], cameras[n1], k0, k1, config, resize_max)

    # Each estimate is seeded and independent, and the estimators release the GIL: one
    # thread per core gives the same results sooner.
    with ThreadPoolExecutor(len(os.sched_getaffinity(0))) as pool:
        return list(pool.map(evaluate, matched))


def pairs_by_mode(names: list[str], mode: str | Path) -> list[Pair]:
    """``all`` pairs, ``consecutive`` ones (in name order), or those of a pairs file."""
    if mode == "all":
        return pairs_exhaustive(names)
    if mode == "consecutive":
        return pairs_sequential(names, 1)
    return read_pairs(Path(mode))


def _json_value(value):
    return None if isinstance(value, float) and np.isnan(value) else value


def write_results(
    output_dir: Path, results: list[PairResult], summaries: dict[str, dict], settings: dict
) -> tuple[Path, Path]:
    """Write ``pose_pairs.csv`` and ``pose_summary.json`` (NaN as null) atomically.

    Returns:
        The two paths.
    """
    output_dir = Path(output_dir)
    rows = [{**asdict(r), "pose_error_deg": r.pose_error_deg} for r in results]
    buffer = io.StringIO()
    fields = [*PairResult.__dataclass_fields__, "pose_error_deg"]
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    csv_path = output_dir / "pose_pairs.csv"
    atomic_write_text(csv_path, buffer.getvalue())
    doc = {
        "settings": settings,
        "summaries": {k: {m: _json_value(v) for m, v in s.items()} for k, s in summaries.items()},
        "pairs": [{k: _json_value(v) for k, v in row.items()} for row in rows],
    }
    json_path = output_dir / "pose_summary.json"
    atomic_write_text(json_path, json.dumps(doc, indent=2) + "\n")
    return csv_path, json_path


def evaluate_sequence(
    sequence: Path,
    work_dir: Path,
    config: PoseEvalConfig,
    features: Path | None = None,
    matches: Path | None = None,
    progress: bool = False,
    overwrite: bool = False,
) -> list[PairResult]:
    """Extract (unless ``features``), match (unless ``matches``) and evaluate a sequence.

    Features and matches made here go to ``work_dir`` (``images.txt``, ``pairs.txt``,
    ``features-<descriptor>.h5``, ``matches-<descriptor>.h5``) and are reused, or
    resumed, by a rerun (remade with ``overwrite``).

    Raises:
        GroundTruthError, MatchInputError, PairsError: unusable input.
        ImageError: an image could not be read.
    """
    image_dir, cameras = load_ground_truth(sequence)
    names = sorted(cameras)
    absent = [n for n in names if not (image_dir / n).is_file()]
    if absent:
        raise GroundTruthError(
            f"{sequence}: ground truth for images not in {image_dir}: {', '.join(absent[:10])}"
        )
    pair_list = pairs_by_mode(names, config.pairs)
    unknown = sorted({n for p in pair_list for n in p} - set(cameras))
    if unknown:
        raise GroundTruthError(
            f"{config.pairs}: images without ground truth in {sequence}: {', '.join(unknown[:10])}"
        )
    work_dir = Path(work_dir)
    pairs_file = work_dir / "pairs.txt"
    write_pairs(pairs_file, pair_list)
    if features is None:
        atomic_write_text(work_dir / "images.txt", "".join(f"{n}\n" for n in names))
        features = work_dir / f"features-{config.extraction.descriptor}.h5"
        report = extract(
            image_dir,
            features,
            config.extraction,
            image_list=work_dir / "images.txt",
            weights=config.weights,
            device=config.device,
            precision=config.precision,
            overwrite=overwrite,
            progress=progress,
        )
        if report.failed:
            raise ImageError("; ".join(report.failed.values()))
    source = H5FeatureSource(features)
    validate_match_input(source, pair_list, str(pairs_file), config.expected_descriptor)
    if matches is None:
        matches = work_dir / f"matches-{source.attrs.get('descriptor', 'features')}.h5"
        match(
            features,
            matches,
            pairs=pairs_file,
            config=config.matcher,
            device=config.device,
            overwrite=overwrite,
            progress=progress,
        )
    else:
        check_same_features(read_attrs(matches), source.attrs, matches)
    return evaluate_matches(sequence.name, cameras, features, matches, pair_list, config)


@dataclass
class PoseEvalReport:
    """The results of :func:`evaluate_poses`, and the files it wrote.

    ``summaries`` maps each sequence name (and ``all``, with several sequences) to the
    metrics of :func:`giftcli.evaluation.pose_metrics.summarize`.
    """

    results: list[PairResult]
    summaries: dict[str, dict]
    pairs_csv: Path
    summary_json: Path
    settings: dict = field(default_factory=dict)


def evaluate_poses(
    dataset: Path,
    output_dir: Path,
    config: PoseEvalConfig = PoseEvalConfig(),
    *,
    features: Path | None = None,
    matches: Path | None = None,
    progress: bool = False,
    overwrite: bool = False,
) -> PoseEvalReport:
    """Evaluate a sequence, or every sequence of a dataset folder; writes the results.

    Each sequence works in ``output_dir/<sequence name>`` (``output_dir`` itself for a
    single sequence); the CSV and JSON go to ``output_dir`` (:func:`write_results`).

    Args:
        dataset: a sequence (``images/`` with ground truth) or a folder of them.
        features, matches: one sequence's files to evaluate instead of making them.
        overwrite: remake the features and matches made by an earlier run.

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
        found = evaluate_sequence(sequence, work, config, features, matches, progress, overwrite)
        summaries[sequence.name] = summarize(found)
        results.extend(found)
    if len(sequences) > 1:
        summaries["all"] = summarize(results)
    settings = {
        "dataset": str(dataset),
        "pairs": str(config.pairs),
        "estimator": config.estimator,
        "threshold_px": config.threshold_px,
        "matcher": json.loads(config.matcher.to_json()),
        "descriptor": (
            read_attrs(features).get("descriptor") if features else config.extraction.descriptor
        ),
    }
    csv_path, json_path = write_results(output_dir, results, summaries, settings)
    return PoseEvalReport(results, summaries, csv_path, json_path, settings)
