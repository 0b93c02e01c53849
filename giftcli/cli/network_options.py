"""The options of the commands that run a network: which descriptor, detector, preset
and precision; their choices and one-line descriptions come from their registries."""

from __future__ import annotations

import click

from ..features.detectors import DETECTORS
from ..features.presets import DEFAULT_SETTINGS, PRESETS
from ..model.precision import PRECISIONS
from ..model.registry import DESCRIPTORS, REGISTRY

precision_option = click.option(
    "--precision",
    type=click.Choice(PRECISIONS),
    default="auto",
    show_default=True,
    help="network compute precision; auto: bf16 where the CPU (AMX-BF16, AVX-512 BF16) or "
    "GPU runs it natively, else fp32. Descriptors are float32 either way",
)
descriptor_choice = click.Choice(DESCRIPTORS)
descriptors_epilog = "\b\nDescriptors (--descriptor):\n" + "\n".join(
    f"  {name:<10} {spec.summary}" for name, spec in REGISTRY.items()
)
"""The one-line description of every descriptor, for the help of the commands that take one."""
presets_epilog = "\b\nPresets (--preset), the settings they stand for:\n" + "\n".join(
    f"  {name:<18} {s.descriptor} on {s.detector} "
    + (f"(grid step {s.grid_step} px)" if s.detector == "grid" else f"({s.max_keypoints} max)")
    + f", images at {s.resize_max} px"
    for name, s in sorted(PRESETS.items())
)
"""One line per preset, for ``gift extract --help``."""
detector_option = click.option(
    "--detector",
    type=click.Choice(sorted(DETECTORS)),
    default=DEFAULT_SETTINGS.detector,
    show_default=True,
    help="dog: OpenCV's SIFT detector (scale, orientation); xfeat: XFeat's keypoints; "
    "grid: every --grid-step px",
)
