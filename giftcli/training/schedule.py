"""The reference learning-rate and exclusion-radius schedules, scaled to any run length.

The reference runs 20k steps: the learning rate climbs from 1e-4 to 1e-3 in ten
steps over the first 12.5 %, holds until 25 %, then falls linearly to 1e-4 at the
end; the negative-mining exclusion radius shrinks from 2 to 1 grid cells over the
first 20 %. Here the same shapes are laid over ``total`` steps.
"""

from __future__ import annotations

import math


def learning_rate(step: int, total: int, lr_max: float = 1e-3, lr_min: float = 1e-4) -> float:
    """Warm-up / hold / linear-decay learning rate at ``step`` of ``total``."""
    f = step / max(total, 1)
    if f < 0.125:
        return min(lr_max, lr_min * (math.floor(f / 0.0125) + 1))
    if f < 0.25:
        return lr_max
    return lr_max - (lr_max - lr_min) * min(1.0, (f - 0.25) / 0.75)


def exclusion_radius(step: int, total: int, start: float = 2.0, end: float = 1.0) -> float:
    """Exclusion radius in grid cells: ``start`` shrinking linearly to ``end`` by 20 %."""
    f = min(1.0, step / max(1.0, 0.2 * total))
    return start + (end - start) * f
