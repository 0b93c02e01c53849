"""A reconstruction's cameras against ground truth, after a similarity alignment.

A model from structure-from-motion has its own frame and scale. The similarity
``x -> s R x + t`` that maps it into the ground truth's frame is fitted to the cameras
(:func:`similarity_from_cameras`): ``R`` is the chordal mean of what each camera's
orientation says it is (a few cameras along a line, as in a Strecha sequence, leave a
fit to the centres alone free to turn about that line), then ``s`` and ``t`` fit the
centres by least squares. Then each registered image's centre error (in the ground
truth's units, metres for Strecha) and rotation error (the angle between its aligned and
true camera orientations) are measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ground_truth import PosedImage
from .pose_metrics import rotation_error_deg


def similarity_from_cameras(
    model: list[PosedImage], truth: list[PosedImage]
) -> tuple[float, np.ndarray, np.ndarray]:
    """The ``(s, R, t)`` of world ``= s R model + t`` for the same cameras in both lists.

    Raises:
        ValueError: fewer than two cameras, or the model's centres all at one place.
    """
    if len(model) < 2 or len(model) != len(truth):
        raise ValueError(f"an alignment needs >= 2 cameras in both, got {len(model)}, {len(truth)}")
    # A camera says world_from_model is R_true^T R_model; their chordal mean, in SO(3).
    U, _, Vt = np.linalg.svd(sum(t.R.T @ m.R for m, t in zip(model, truth, strict=True)))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    centres = np.array([m.center for m in model]) @ R.T
    true_centres = np.array([t.center for t in truth])
    a, b = centres - centres.mean(0), true_centres - true_centres.mean(0)
    if (a**2).sum() < 1e-24:
        raise ValueError("the model's camera centres coincide")
    s = float((a * b).sum() / (a**2).sum())
    return s, R, true_centres.mean(0) - s * centres.mean(0)


@dataclass(frozen=True)
class CameraErrors:
    """How well a model's cameras agree with the ground truth (NaN where < 3 common)."""

    num_common: int
    median_centre_error: float
    median_rotation_error_deg: float


def camera_errors(model: dict[str, PosedImage], truth: dict[str, PosedImage]) -> CameraErrors:
    """Centre and rotation errors of the images of ``model`` that ``truth`` has, after
    aligning the model onto the ground truth (:func:`similarity_from_cameras`)."""
    names = sorted(set(model) & set(truth))
    if len(names) < 3:
        return CameraErrors(len(names), math.nan, math.nan)
    s, R, t = similarity_from_cameras([model[n] for n in names], [truth[n] for n in names])
    centres = np.array([model[n].center for n in names])
    true_centres = np.array([truth[n].center for n in names])
    centre_errors = np.linalg.norm((s * centres @ R.T + t) - true_centres, axis=1)
    # world_from_model is x -> s R x + t, so an aligned camera's rotation is R_cam R^T.
    rotation_errors = [rotation_error_deg(truth[n].R, model[n].R @ R.T) for n in names]
    return CameraErrors(
        len(names), float(np.median(centre_errors)), float(np.median(rotation_errors))
    )
