"""Seconds per training step, fp32 against bf16, for stage 1, stage 2 (gift, gift-dw) and vcnn.

Each row is a short ``gift train`` run (``--steps`` steps, no validation) on the training
images of ``make data``, in a temporary run folder, with the CPU recipe's settings
(320x240, batch 2, 256 points, wide-half mix); the median of the per-step times in its
log.csv after the first two steps (warm-up) is reported. Stage 2 starts from a stage-1
extractor taken from the shipped ``gift`` weights. docs/performance.md records a run.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
ROWS = (
    ("stage 1 (gift CNN)", ["--model", "gift", "--stage2-steps", "0"]),
    ("stage 2 (gift)", ["--model", "gift", "--stage1-from", "{stage1}"]),
    ("stage 2 (gift-dw)", ["--model", "gift-dw", "--stage1-from", "{stage1}"]),
    ("vcnn", ["--model", "vcnn", "--stage2-steps", "0"]),
)


def step_seconds(run_dir: Path) -> float:
    """Median seconds per step of a run's log after its first two steps."""
    with open(run_dir / "log.csv", newline="") as f:
        seconds = [float(row["seconds"]) for row in csv.DictReader(f)]
    return statistics.median(seconds[2:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        state = torch.load(ROOT / "weights" / "gift.pt", weights_only=True)
        extractor = {k[10:]: v for k, v in state.items() if k.startswith("extractor.")}
        torch.save({"model": extractor}, tmp / "stage1.pt")
        print(f"seconds per training step (median of steps 3..{args.steps}), 2 threads")
        print("| stage | fp32 | bf16 | fp32 / bf16 |\n|---|---:|---:|---:|")
        for row, (label, options) in enumerate(ROWS):
            times = {}
            for precision in ("fp32", "bf16"):
                run = tmp / f"row{row}-{precision}"
                steps = ["--stage1-steps", str(args.steps), "--stage2-steps", str(args.steps)]
                command = [
                    sys.executable, "-m", "giftcli", "train", str(ROOT / "data" / "wallpapers"),
                    "--image-list", str(ROOT / "data" / "train_images.txt"),
                    "-o", str(run / "w.pt"), "--run-dir", str(run), "--motion", "wide-half",
                    "--precision", precision, "-q", *steps,
                    *(o.format(stage1=tmp / "stage1.pt") for o in options),
                ]  # fmt: skip
                subprocess.run(command, check=True)
                times[precision] = step_seconds(run)
            ratio = times["fp32"] / times["bf16"]
            print(f"| {label} | {times['fp32']:.2f} | {times['bf16']:.2f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
