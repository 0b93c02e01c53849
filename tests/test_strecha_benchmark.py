"""``benchmarks/strecha.py`` on a small release-layout copy of the bundled posed scene:
the tables it writes, what it keeps for a rerun, and the message when the data is missing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from giftcli.evaluation.ground_truth import load_ground_truth, write_strecha_camera
from giftcli.io.h5_reading import read_attrs

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "benchmarks" / "strecha.py"


def release_copy(tmp_path: Path) -> Path:
    """The demo scene laid out as the public Strecha release lays a sequence out, under
    the name of one of its sequences."""
    _, cameras = load_ground_truth(ROOT / "benchmarks" / "demo_scene")
    sequence = tmp_path / "release" / "fountain-P11"
    shutil.copytree(ROOT / "benchmarks" / "demo_scene" / "images", sequence / "images")
    (sequence / "gt_dense_cameras").mkdir()
    for camera in cameras.values():
        write_strecha_camera(sequence / "gt_dense_cameras" / f"{camera.name}.camera", camera)
    (sequence / "K.txt").write_text("ignored\n")
    return sequence.parent


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600
    )


def test_the_benchmark_reports_poses_rolled_pairs_and_a_reconstruction(tmp_path):
    data, results = release_copy(tmp_path), tmp_path / "results"
    common = ["--data", str(data), "--results", str(results), "--sequences", "fountain-P11"]
    entries = ["--descriptors", "sift,sift@0.8", "--max-keypoints", "1024", "--no-colmap", "-q"]
    done = run(*common, *entries)
    assert done.returncode == 0, done.stderr
    report = (results / "strecha.md").read_text()
    assert "| fountain-P11 | " in report and "| 0.821 | 1.268 | 0.587 |" in report  # the paper's
    doc = json.loads((results / "strecha.json").read_text())
    # sift@0.8: the same features matched with Lowe's ratio test, as a row of its own
    plain, ratio = (
        read_attrs(results / f"{e}-640px-1024" / "fountain-P11" / "upright" / "matches-sift.h5")
        for e in ("sift", "sift@0.8")
    )
    assert json.loads(plain["matcher_config"])["ratio"] is None
    assert json.loads(ratio["matcher_config"])["ratio"] == 0.8
    assert "| sift@0.8 | " in report and "sift@0.8" in doc["table"]
    figures = doc["table"]["sift"]["fountain-P11"]
    assert len(figures["upright"]["pose_error"]) == 28  # every pair of 8 views
    assert figures["upright"]["gap"].count(1) == 7
    assert sorted(figures["rolled"]["gap"]) == [1] * 7 + [2] * 6  # the neighbour pairs
    # SIFT holds on the rendered scene upright and rolled alike, and maps every view.
    upright, rolled = (np.median(figures[p]["pose_error"]) for p in ("upright", "rolled"))
    assert upright < 2.0 and rolled < 2.0
    model = figures["reconstruction"]
    assert model["registered"] == model["images"] == 8 and model["centre_error_m"] < 0.1
    # A rerun reports from what the first kept, without the work.
    cache = results / "sift-640px-1024" / "fountain-P11" / "figures.json"
    stamp = cache.stat().st_mtime_ns
    again = run(*common, *entries)
    assert again.returncode == 0 and cache.stat().st_mtime_ns == stamp
    assert json.loads((results / "strecha.json").read_text())["table"] == doc["table"]


def test_missing_data_says_where_to_get_it(tmp_path):
    done = run("--data", str(tmp_path / "nowhere"), "--no-colmap")
    assert done.returncode != 0
    assert "openMVG/SfM_quality_evaluation" in done.stderr and "Traceback" not in done.stderr
    (tmp_path / "release").mkdir()
    done = run("--data", str(tmp_path / "release"), "--sequences", "castle-P19", "--no-colmap")
    assert done.returncode != 0 and "no sequence castle-P19" in done.stderr
    done = run("--data", str(tmp_path / "release"), "--descriptors", "sift@1.5", "--no-colmap")
    assert done.returncode != 0 and "the ratio after @ must be in (0, 1]" in done.stderr
