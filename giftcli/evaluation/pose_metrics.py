"""Relative-pose metrics: per-pair errors and their summaries (the GIFT paper's Table 6
rotation error, SuperGlue's pose AUC), as a table.

Per pair: the rotation error (the angle of ``R_est R_gt^T``), the translation direction
error (the angle between the estimated and true ``t_0to1``; no sign folding, the
cheirality check fixes the sign), the number of matches and of RANSAC inliers. A pair
with fewer than 5 matches or a failed estimate scores 180 degrees on both errors:
failures are counted, never dropped and never 0.

Per sequence (and over all pairs): the mean and median errors, the fractions of
pairs with a rotation error under 5/10/20 degrees, and the pose AUC at 5/10/20
degrees of ``max(rotation error, translation error)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

THRESHOLDS_DEG = (5, 10, 20)
FAILED_DEG = 180.0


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
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1]
    (the curve joins its points linearly, SuperGlue's trapezoids)."""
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
        area = float(np.sum(np.diff(e) * (r[1:] + r[:-1]) / 2))  # np.trapezoid: NumPy >= 2
        aucs.append(area / t)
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
