"""gift: GIFT local features (group-invariant descriptors) for matching and SfM.

The functions a script uses, each the step of one ``gift`` command and each returning
what it wrote (docs/usage.md, "Using the Python API")::

    extract        a folder of images -> features file and/or COLMAP database
    make_pairs     images or a features file -> pairs file
    match          features + pairs -> matches file and/or COLMAP database
    import_colmap  features + matches -> COLMAP database with verified pairs
    reconstruct    COLMAP database -> model folder
    evaluate_poses posed images (+ features, matches) -> pose errors, CSV and JSON
    load_descriptor, make_detector: describe an image's keypoints yourself

``PRESETS`` names the common extraction settings (``PRESETS[DEFAULT_PRESET]``,
``"gift-xf-dog-4k"``, is ``gift extract``'s default). Importing gift sets its CPU runtime defaults
(:mod:`giftcli.runtime.cpu_defaults`) where the environment does not, before torch loads.
"""

__version__ = "0.1.0"
__program__ = "gift"  # the command, and the name of its cache folder

from .runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()

from .dispatch import extract, match
from .evaluation.pose_eval import PoseEvalConfig, PoseEvalReport, evaluate_poses
from .features.descriptors import load_descriptor
from .features.detectors import DETECTORS, make_detector
from .features.extraction import ExtractReport
from .features.presets import DEFAULT_PRESET, PRESETS, ExtractSettings
from .io.features_file import read_features
from .io.images import read_image
from .io.matches_file import read_matches
from .matching.match_pairs import MatchReport
from .matching.mutual_nn import MatchConfig
from .matching.pairs import make_pairs
from .model.registry import DESCRIPTORS
from .sfm.colmap_import import ImportReport, import_colmap
from .sfm.reconstruction import ReconstructionReport, reconstruct
from .types import Features, Keypoints

__all__ = [
    "DEFAULT_PRESET",
    "DESCRIPTORS",
    "DETECTORS",
    "PRESETS",
    "ExtractReport",
    "ExtractSettings",
    "Features",
    "ImportReport",
    "Keypoints",
    "MatchConfig",
    "MatchReport",
    "PoseEvalConfig",
    "PoseEvalReport",
    "ReconstructionReport",
    "evaluate_poses",
    "extract",
    "import_colmap",
    "load_descriptor",
    "make_detector",
    "make_pairs",
    "match",
    "read_features",
    "read_image",
    "read_matches",
    "reconstruct",
]
