"""``benchmarks/compare_runs.py``: group means, differences and their bootstrap range."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from giftcli.data.synthetic_views import SPLITS

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "compare_runs.py"


def write_run(folder: Path, name: str, pck: dict[str, list[float]]) -> str:
    """A quality.py results folder whose pairs of ``name`` score ``pck[split]``."""
    folder.mkdir()
    pairs = [
        {"split": s, "pair": f"{s}/{i:04d}", "descriptor": name, "pck": {"pck@5": v}}
        for s, values in pck.items()
        for i, v in enumerate(values)
    ]
    (folder / "quality.json").write_text(json.dumps({"pairs": pairs}))
    return f"{folder}:{name}"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def rows(stdout: str) -> dict[str, list[str]]:
    return {
        line.split()[0]: line.split() for line in stdout.splitlines() if line[:6].strip() in SPLITS
    }


def test_means_differences_and_a_shift_that_the_bootstrap_cannot_blur(tmp_path):
    base = {s: [0.1 * i + 0.05 * k for i in range(5)] for k, s in enumerate(SPLITS)}
    a = [write_run(tmp_path / f"a{j}", "gift", base) for j in range(2)]
    # B: +10 points on every illum pair; on es one seed +20 and the other 0 (mean +10).
    shifted = dict(base, illum=[v + 0.1 for v in base["illum"]])
    b0 = write_run(tmp_path / "b0", "gift-s", dict(shifted, es=[v + 0.2 for v in base["es"]]))
    b1 = write_run(tmp_path / "b1", "gift-s", shifted)
    result = run("--a", *a, "--b", b0, b1)
    assert result.returncode == 0, result.stderr
    table = rows(result.stdout)
    mean_a, mean_b, diff, lo, _, hi = table["illum"][1:7]
    assert float(mean_a) == 20.0 and float(mean_b) == 30.0
    assert (diff, lo, hi) == ("+10.00", "+10.00", "+10.00")  # every pair moved alike
    assert table["es"][3] == "+10.00" and table["view"][3] == "+0.00"
    assert table["es"][-5:] == ["30.00", "30.00", "/", "50.00", "30.00"]  # per run: A / B


def test_bad_run_specs_get_a_one_line_error(tmp_path):
    a = write_run(tmp_path / "a", "gift", {s: [0.5, 0.5] for s in SPLITS})
    result = run("--a", a, "--b", str(tmp_path / "missing") + ":gift")
    assert result.returncode != 0 and "missing" in result.stderr and "quality.json" in result.stderr
    result = run("--a", a, "--b", str(tmp_path / "a") + ":other")
    assert result.returncode != 0 and "no pairs of descriptor 'other'" in result.stderr
    fewer = write_run(tmp_path / "c", "gift", {s: [0.5] for s in SPLITS})
    result = run("--a", a, "--b", fewer)
    assert result.returncode != 0 and "same illum pairs" in result.stderr
