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
        "(the default), fp32 / SIFT's detect + describe, timed in turn over 7 rounds: ",
        "CPU: ",
    ):
        assert row in result.stdout
    assert "CNN stage: 87.3 GFLOP per image" in result.stdout


def test_speed_benchmark_checks_its_folder_photos_before_timing(tmp_path: Path):
    """Without the training photos' list (``make data``) the folder throughput fails at
    once, naming the file, instead of after the timings."""
    copy = tmp_path / "benchmarks" / "speed.py"
    copy.parent.mkdir()
    copy.write_text(SCRIPT.read_text())
    result = subprocess.run(
        [sys.executable, str(copy), "--folder-images", "4"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0
    assert f"{tmp_path / 'data' / 'train_images.txt'}: missing" in result.stderr
    assert "gift speed" not in result.stdout
