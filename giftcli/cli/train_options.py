"""``gift train``'s options that change the architecture a run trains: they reach the
command as one :class:`giftcli.training.train_config.ModelChanges`."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import click

from ..model.group_sampling import BLURS
from ..training.train_config import ModelChanges

_OPTIONS = (
    click.option(
        "--window",
        "window_mode",
        type=click.Choice(["scale", "detector"]),
        default=None,
        help="gift-dw: the windows that follow the detections: scale and rotation (detector), "
        "or scale only, rotations fixed at -90..90 deg (scale) [default: the architecture's, "
        "detector]",
    ),
    click.option(
        "--window-reference-size",
        type=click.FloatRange(min=0.0, min_open=True),
        default=None,
        help="gift-dw: keypoint diameter in px whose group window starts at full resolution "
        "[default: the architecture's, 2.0]",
    ),
    click.option(
        "--window-scale-step",
        type=click.FloatRange(min=0.0, max=1.0, min_open=True, max_open=True),
        default=None,
        help="gift-dw: scale ratio between the levels of a window (0.7071: half octaves, "
        "a window spans 2 octaves; 0.5: octaves) [default: the architecture's, 0.7071]",
    ),
    click.option(
        "--window-depth",
        type=click.IntRange(min=5),
        default=None,
        help="gift-dw: scale levels of the sampled pyramid [default: the architecture's, 11]",
    ),
    click.option(
        "--window-blur",
        type=click.Choice(BLURS),
        default=None,
        help="gift-dw, gift-xf: anti-aliasing of the pyramid's levels (area: each level as "
        "sharp as a photo at that scale) [default: the architecture's, cumulative]",
    ),
    click.option(
        "--centre-share",
        type=click.FloatRange(min=0.0, max=1.0, max_open=True),
        default=None,
        help="gift models: share of the descriptor's similarity given to the backbone's own "
        "feature at each keypoint's group element, beside the group embedding (0: the "
        "embedding alone) [default: the architecture's]",
    ),
)


def model_change_options(command: Callable) -> Callable:
    """Add the options to ``command``, which takes them as ``changes: ModelChanges``."""

    @functools.wraps(command)
    def with_changes(*args, **kwargs):
        fields = {f.name: kwargs.pop(f.name) for f in dataclasses.fields(ModelChanges)}
        return command(*args, changes=ModelChanges(**fields), **kwargs)

    for option in reversed(_OPTIONS):
        with_changes = option(with_changes)
    return with_changes
