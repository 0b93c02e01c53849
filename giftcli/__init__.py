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
``"gift-xf-lite-dog-4k"``, is ``gift extract``'s default). Importing gift sets its CPU
runtime defaults (:mod:`giftcli.runtime.cpu_defaults`) where the environment does not,
before torch loads; the names above are imported on first use.
"""

__version__ = "0.1.0"
__program__ = "gift"  # the command, and the name of its cache folder

import importlib

from .runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()

_API = {
    "DEFAULT_PRESET": "features.presets",
    "DESCRIPTORS": "model.registry",
    "DETECTORS": "features.detectors",
    "PRESETS": "features.presets",
    "ExtractReport": "features.extraction",
    "ExtractSettings": "features.presets",
    "Features": "types",
    "ImportReport": "sfm.colmap_import",
    "Keypoints": "types",
    "MatchConfig": "matching.mutual_nn",
    "MatchReport": "matching.match_pairs",
    "PoseEvalConfig": "evaluation.pose_eval",
    "PoseEvalReport": "evaluation.pose_eval",
    "ReconstructionReport": "sfm.reconstruction",
    "evaluate_poses": "evaluation.pose_eval",
    "extract": "dispatch",
    "import_colmap": "sfm.colmap_import",
    "load_descriptor": "features.descriptors",
    "make_detector": "features.detectors",
    "make_pairs": "matching.pairs",
    "match": "dispatch",
    "read_features": "io.features_file",
    "read_image": "io.images",
    "read_matches": "io.matches_file",
    "reconstruct": "sfm.reconstruction",
}
"""The public API, by the module that defines each name: imported on first use, so
that ``import giftcli`` (and ``gift --help``) does not load torch."""

__all__ = sorted(_API)


def __getattr__(name: str) -> object:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
