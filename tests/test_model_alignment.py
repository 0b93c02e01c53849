"""Camera errors of a model after a similarity alignment to the ground truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from giftcli.evaluation.ground_truth import PosedImage, pinhole
from giftcli.evaluation.model_alignment import camera_errors, similarity_from_cameras
from giftcli.evaluation.plane_scenes import look_at


def cameras_on_a_line(n: int = 8) -> dict[str, PosedImage]:
    """Strecha-like: cameras along a 7 m line, all looking at one facade."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    out = {}
    for i, x in enumerate(np.linspace(-3.5, 3.5, n)):
        R, t = look_at(np.array([x, 0.1 * i, -8.0]), np.array([0.0, 0.0, 0.0]))
        out[f"{i:04d}.jpg"] = pinhole(f"{i:04d}.jpg", K, R, t, 640, 480)
    return out


def in_model_frame(truth: dict[str, PosedImage], s: float, R: np.ndarray, t: np.ndarray):
    """The cameras of ``truth`` in a frame where world = s R model + t."""
    out = {}
    for name, cam in truth.items():
        centre = R.T @ (cam.center - t) / s
        R_model = cam.R @ R
        out[name] = PosedImage(name, 640, 480, cam.model, cam.params, R_model, -R_model @ centre)
    return out


def test_a_known_similarity_is_recovered_and_the_errors_vanish():
    truth = cameras_on_a_line()
    R = cv2.Rodrigues(np.array([0.3, -1.1, 0.7]))[0]
    model = in_model_frame(truth, 0.37, R, np.array([4.0, -2.0, 9.0]))
    s, R_fit, t_fit = similarity_from_cameras(list(model.values()), list(truth.values()))
    assert s == pytest.approx(0.37)
    np.testing.assert_allclose(R_fit, R, atol=1e-9)
    np.testing.assert_allclose(t_fit, [4.0, -2.0, 9.0], atol=1e-9)
    errors = camera_errors(model, truth)
    assert errors.num_common == 8
    assert errors.median_centre_error < 1e-9 and errors.median_rotation_error_deg < 1e-6


def test_errors_are_measured_in_the_ground_truths_units():
    truth = cameras_on_a_line()
    model = in_model_frame(truth, 2.0, np.eye(3), np.zeros(3))
    # Move each model camera 0.05 model units (0.1 m) and turn it by 1 degree, every
    # other one the other way (an error common to all is the alignment's to take).
    turned = {}
    for name, cam in model.items():
        sign = 1 if int(name[:4]) % 2 else -1
        dR = cv2.Rodrigues(np.array([0.0, sign * np.radians(1.0), 0.0]))[0]
        centre = cam.center + np.array([0.0, 0.0, 0.05]) * sign
        R_new = dR @ cam.R
        turned[name] = PosedImage(name, 640, 480, cam.model, cam.params, R_new, -R_new @ centre)
    errors = camera_errors(turned, truth)
    assert errors.median_centre_error == pytest.approx(0.1, rel=0.15)  # not 0.05: metres
    assert errors.median_rotation_error_deg == pytest.approx(1.0, rel=0.05)


def test_fewer_than_three_common_cameras_give_nan():
    truth = cameras_on_a_line()
    model = {k: truth[k] for k in list(truth)[:2]}
    errors = camera_errors(model, truth)
    assert errors.num_common == 2 and math.isnan(errors.median_centre_error)
