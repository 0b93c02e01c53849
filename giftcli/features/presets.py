"""Named extraction settings: what to detect and describe, and at which resolution."""

from __future__ import annotations

from dataclasses import dataclass

from ..model.registry import DEFAULT_DESCRIPTOR, DESCRIPTORS, PAPER_DESCRIPTOR, SIFT_PEER
from ..model.xfeat import XFEAT


@dataclass(frozen=True)
class ExtractSettings:
    """How features are made (``gift extract``'s ``--descriptor``, ``--detector``,
    ``--max-keypoints``, ``--grid-step`` and ``--resize-max``).

    The field defaults are the product's default settings, :data:`DEFAULT_PRESET`: every
    command that extracts or evaluates takes its defaults from here.
    ``resize_max`` is the longer side the network sees (0: full size); keypoints are
    always stored in original-image pixels.
    """

    descriptor: str = DEFAULT_DESCRIPTOR
    detector: str = "dog"
    max_keypoints: int = 4096
    grid_step: int = 8
    resize_max: int = 640


DEFAULT_PRESET = f"{DEFAULT_DESCRIPTOR}-dog-4k"
"""The name of the default settings, :class:`ExtractSettings`'s field defaults:
the default descriptor on 4096 DoG keypoints (:data:`giftcli.model.registry.DEFAULT_DESCRIPTOR`)."""

DEFAULT_SETTINGS = ExtractSettings()
"""The settings every command uses when none are given (``PRESETS[DEFAULT_PRESET]``)."""

PRESETS: dict[str, ExtractSettings] = {
    **{f"{name}-dog-4k": ExtractSettings(name) for name in DESCRIPTORS},
    f"{XFEAT}-{XFEAT}-4k": ExtractSettings(XFEAT, detector=XFEAT),
    f"{PAPER_DESCRIPTOR}-dog-2k": ExtractSettings(PAPER_DESCRIPTOR, max_keypoints=2048),
    f"{SIFT_PEER}-dog-2k": ExtractSettings(SIFT_PEER, max_keypoints=2048),
    f"{PAPER_DESCRIPTOR}-grid-8": ExtractSettings(PAPER_DESCRIPTOR, detector="grid", grid_step=8),
}
"""The common settings by name: ``<descriptor>-<detector>-<keypoints or grid step>``, at
the default ``resize_max`` of 640 px (:data:`DEFAULT_PRESET` is ``gift extract``'s)."""
