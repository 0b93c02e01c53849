"""COLMAP's geometric verification of the matched pairs of a database."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class VerificationOptions:
    """COLMAP geometric verification: RANSAC error in px, minimum inliers, threads, and
    the RANSAC seed (fixed, so that the same input gives the same database)."""

    max_error_px: float = 4.0
    min_num_inliers: int = 15
    num_threads: int = -1
    random_seed: int = 0


def verify_database(database: Path, options: VerificationOptions = VerificationOptions()) -> None:
    """Run COLMAP's geometric verification on every matched pair not yet verified.

    The resulting two-view geometries have their configuration set (CALIBRATED when
    both cameras have a known focal length, else UNCALIBRATED, PLANAR, ...). The
    matches must be valid: call this only on databases written through this module.
    """
    import pycolmap

    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.min_num_inliers = options.min_num_inliers
    two_view.ransac.max_error = options.max_error_px
    two_view.ransac.min_inlier_ratio = 0.1  # hloc's values for learned features
    two_view.ransac.max_num_trials = 20000
    two_view.ransac.random_seed = options.random_seed
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = options.num_threads
    pycolmap.geometric_verification(
        str(database), verifier, pycolmap.ExistingMatchedPairingOptions(), two_view
    )
