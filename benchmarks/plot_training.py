"""Learning curves of training runs: loss (smoothed) and validation PCK@5 per stage.

Usage: python benchmarks/plot_training.py runs/gift runs/vcnn -o docs/img/training.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _read(run: Path) -> dict[str, list[dict]]:
    stages: dict[str, list[dict]] = {}
    with open(run / "log.csv", newline="") as f:
        for row in csv.DictReader(f):
            stages.setdefault(row["stage"], []).append(row)
    return stages


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("-o", "--output", type=Path, required=True)
    parser.add_argument("--smooth", type=int, default=25, help="moving-average window (steps)")
    args = parser.parse_args()
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    for run in args.runs:
        for stage, rows in _read(run).items():
            label = f"{run.name}/{stage}"
            steps = np.array([int(r["step"]) for r in rows])
            loss = np.array([float(r["loss"]) for r in rows])
            k = min(args.smooth, len(loss))
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            ax_loss.plot(steps[k - 1 :], smooth, label=label)
            val = [(int(r["step"]), float(r["val_pck5"])) for r in rows if r["val_pck5"]]
            if val:
                ax_val.plot(*zip(*val, strict=True), marker="o", label=label)
    ax_loss.set(
        xlabel="step", ylabel=f"triplet loss (moving mean of {args.smooth})", title="training loss"
    )
    ax_val.set(
        xlabel="step",
        ylabel="mean PCK@5 over validation splits",
        title="validation (held-out wallpapers)",
    )
    for ax in (ax_loss, ax_val):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)


if __name__ == "__main__":
    main()
