"""PCK as in-plane rotation or scale grows (the paper's Fig. 5), as a CSV and a PNG plot.

Each image (centre-cropped to 480x360) is paired with itself rotated about its centre
by each angle, or zoomed in about its centre by each factor (image 1 shows the central
``1/s`` of image 0, so no background enters); rotated corners are filled from the next
image. Image 0 is detected and described once; PCK is as in :mod:`giftcli.evaluation.pck`.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..data.synthetic_views import rotation_homography, scale_homography, warp_homography
from ..runtime.atomic import atomic_write_bytes, atomic_write_text
from ..runtime.progress import progress_bar
from ..types import Descriptor, Detector
from .pck import THRESHOLDS, PairScore, detect_and_describe, mean_pck, score_pair

if TYPE_CHECKING:  # matplotlib loads only when a plot is drawn
    from matplotlib.figure import Figure

SWEEPS = {
    "rotation": (0, 30, 60, 90, 120, 150, 180),
    "scale": (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0),
}
"""Default values of each sweep: degrees, zoom factors."""
_AXIS_LABEL = {"rotation": "rotation (deg)", "scale": "scale factor"}
_COLOURS = tuple(f"C{i}" for i in range(10))
"""matplotlib's ten default colours."""
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
"""Seven markers: with ten colours (coprime counts), 70 lines before a pair repeats."""


@dataclass
class SweepResult:
    """Per-pair scores of one sweep: ``scores[descriptor][i]`` are those at ``values[i]``."""

    kind: str
    values: tuple[float, ...]
    thresholds: tuple[float, ...]
    descriptors: list[str]
    scores: dict[str, list[list[PairScore]]] = field(default_factory=dict)

    def rows(self) -> list[dict]:
        """One row per (descriptor, value): mean PCK fractions and pair counts."""
        return [
            {"descriptor": name, self.kind: v, **mean_pck(self.scores[name][i], self.thresholds)}
            for name in self.descriptors
            for i, v in enumerate(self.values)
        ]

    def to_csv(self) -> str:
        """:meth:`rows` as CSV (empty cells where no pair was scored)."""
        buffer = io.StringIO()
        pck_keys = [f"pck@{t:g}" for t in self.thresholds]
        fields = ["descriptor", self.kind, *pck_keys, "pairs", "scored"]
        writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in self.rows():
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
        return buffer.getvalue()

    def to_markdown(self, threshold: float = 5) -> str:
        """PCK@``threshold`` (%) per swept value (rows) and descriptor (columns)."""
        key = f"pck@{threshold:g}"
        lines = [
            f"PCK@{threshold:g} (%) against {_AXIS_LABEL[self.kind]}",
            "",
            f"| {self.kind} | pairs | " + " | ".join(self.descriptors) + " |",
            "|---:|---:|" + "---:|" * len(self.descriptors),
        ]
        for i, v in enumerate(self.values):
            means = [mean_pck(self.scores[n][i], self.thresholds) for n in self.descriptors]
            cells = ["n/a" if m[key] is None else f"{100 * m[key]:.1f}" for m in means]
            pairs = f"{means[0]['scored']}" if means else "0"
            lines.append(f"| {v:g} | {pairs} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def figure(self, threshold: float = 5) -> Figure:
        """A matplotlib Figure of PCK@``threshold`` (%) against the swept value: one line
        per descriptor, each its own pair of colour and marker (:data:`_COLOURS` x
        :data:`_MARKERS`), the legend beside the axes so that it hides no line."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        key = f"pck@{threshold:g}"
        fig = Figure(figsize=(6.2, 3.6), dpi=120)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        for i, name in enumerate(self.descriptors):
            ys = [mean_pck(s, self.thresholds)[key] for s in self.scores[name]]
            ax.plot(
                self.values,
                [np.nan if y is None else 100 * y for y in ys],
                color=_COLOURS[i % len(_COLOURS)],
                marker=_MARKERS[i % len(_MARKERS)],
                label=name,
            )
        ax.set_xlabel(_AXIS_LABEL[self.kind])
        ax.set_ylabel(f"PCK@{threshold:g} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize="small")
        fig.tight_layout()
        return fig

    def plot_png(self, threshold: float = 5) -> bytes:
        """PNG bytes of :meth:`figure`."""
        buffer = io.BytesIO()
        self.figure(threshold).savefig(buffer, format="png", bbox_inches="tight")
        return buffer.getvalue()


def sweep_homography(kind: str, value: float, size: tuple[int, int]) -> np.ndarray:
    """The homography of one sweep step for a (W, H) image."""
    if kind == "rotation":
        return rotation_homography(value, size)
    if kind == "scale":
        return scale_homography(value, size)
    raise ValueError(f"unknown sweep {kind!r}; choose from {sorted(SWEEPS)}")


def sweep_pck(
    images: list[np.ndarray],
    detector: Detector,
    descriptors: list[Descriptor],
    kind: str,
    values: tuple[float, ...] | None = None,
    thresholds: tuple[float, ...] = THRESHOLDS,
    progress: bool = False,
) -> SweepResult:
    """PCK of every descriptor on each image paired with its rotated or zoomed self.

    Args:
        images: (H, W, 3) uint8 RGB images, e.g. from
            :func:`giftcli.data.synthetic_views.crop_to_size`.
        kind: ``"rotation"`` or ``"scale"``.
        values: the angles (deg) or zoom factors; default :data:`SWEEPS` ``[kind]``.
    """
    if kind not in SWEEPS:
        raise ValueError(f"unknown sweep {kind!r}; choose from {sorted(SWEEPS)}")
    values = tuple(SWEEPS[kind] if values is None else values)
    result = SweepResult(kind, values, tuple(thresholds), [d.name for d in descriptors])
    result.scores = {d.name: [[] for _ in values] for d in descriptors}
    steps = [(i, k) for i in range(len(images)) for k in range(len(values))]
    f0, f0_index = None, -1
    with progress_bar(steps, f"sweep {kind}", progress) as bar:
        for i, k in bar:
            if i != f0_index:
                f0, f0_index = detect_and_describe(images[i], detector, descriptors), i
            size = next(iter(f0.values())).image_size
            H = sweep_homography(kind, values[k], size)
            background = images[(i + 1) % len(images)] if len(images) > 1 else None
            image1 = warp_homography(images[i], H, size, background)
            f1 = detect_and_describe(image1, detector, descriptors)
            for name, score in score_pair(f0, f1, H, thresholds).items():
                result.scores[name][k].append(score)
    return result


def write_sweep(result: SweepResult, out_dir: Path) -> tuple[Path, Path]:
    """Write ``sweep_<kind>.csv`` and ``sweep_<kind>.png`` (PCK@5) into ``out_dir``."""
    out_dir = Path(out_dir)
    csv_path, png_path = out_dir / f"sweep_{result.kind}.csv", out_dir / f"sweep_{result.kind}.png"
    atomic_write_text(csv_path, result.to_csv())
    atomic_write_bytes(png_path, result.plot_png())
    return csv_path, png_path
