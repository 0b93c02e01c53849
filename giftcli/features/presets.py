"""Named extraction settings: what to detect and describe, and at which resolution."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ExtractSettings:
    """How features are made (``gift extract``'s ``--descriptor``, ``--detector``,
    ``--max-keypoints``, ``--grid-step`` and ``--resize-max``).

    The field defaults are the product's default settings, :data:`DEFAULT_PRESET`: every
    command that extracts or evaluates takes its defaults from here.
    ``resize_max`` is the longer side the network sees (0: full size); keypoints are
    always stored in original-image pixels.
    """

    descriptor: str = "gift-xf"
    detector: str = "dog"
    max_keypoints: int = 4096
    grid_step: int = 8
    resize_max: int = 640


DEFAULT_PRESET = "gift-xf-dog-4k"
"""The name of the default settings, :class:`ExtractSettings`'s field defaults:
``gift-xf`` on 4096 DoG keypoints, the winner on real photographs upright and rolled
(docs/model.md, "Which descriptor")."""

DEFAULT_SETTINGS = ExtractSettings()
"""The settings every command uses when none are given (``PRESETS[DEFAULT_PRESET]``)."""

PRESETS: dict[str, ExtractSettings] = {
    "gift-dog-4k": ExtractSettings("gift"),
    "gift-r-dog-4k": ExtractSettings("gift-r"),
    "gift-dw-dog-4k": ExtractSettings("gift-dw"),
    "gift-s-dog-4k": ExtractSettings("gift-s"),
    "gift-xf-dog-4k": ExtractSettings("gift-xf"),
    "gift-xf-s-dog-4k": ExtractSettings("gift-xf-s"),
    "xfeat-dog-4k": ExtractSettings("xfeat"),
    "xfeat-xfeat-4k": ExtractSettings("xfeat", detector="xfeat"),
    "vcnn-dog-4k": ExtractSettings("vcnn"),
    "sift-dog-4k": ExtractSettings("sift"),
    "gift-dog-2k": ExtractSettings("gift", max_keypoints=2048),
    "sift-dog-2k": ExtractSettings("sift", max_keypoints=2048),
    "gift-grid-8": ExtractSettings("gift", detector="grid", grid_step=8),
}
"""The common settings by name: ``<descriptor>-<detector>-<keypoints or grid step>``, at
the default ``resize_max`` of 640 px (:data:`DEFAULT_PRESET` is ``gift extract``'s)."""
