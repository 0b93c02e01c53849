"""``benchmarks/speed.py`` runs and reports every stage (timings are not asserted)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "speed.py"


@pytest.mark.slow
def test_speed_benchmark_reports_every_stage():
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--repeats", "1", "--threads", "1", "--folder-images", "0"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    rows = ("warps (25", "CNN, gift", "naive reference", "group CNN", "OpenCV SIFT", "matmul")
    for row in (
        *rows,
        "CNN, gift, bf16",
        "gift-dw describe",
        "passes in order",
        "bf16 describe:",
        "gift-xf describe / gift-dw's, fp32, timed in turn over 3 rounds: ",
        "CPU: ",
    ):
        assert row in result.stdout
    assert "CNN stage: 87.3 GFLOP per image" in result.stdout
