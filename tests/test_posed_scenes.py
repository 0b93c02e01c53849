"""``benchmarks/posed_scenes.py``: the rendered scenes span the ranges they are named for,
and the script prints a table per scene with unregistered rows skipped and named."""

from __future__ import annotations

import json
import subprocess
import sys
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from giftcli.evaluation.ground_truth import cam1_from_cam0
from giftcli.evaluation.pose_metrics import rotation_error_deg
from giftcli.model.registry import DESCRIPTORS

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "posed_scenes.py"


@pytest.fixture
def posed_scenes(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPT.parent))
    import posed_scenes

    return posed_scenes


def scene(module, name):
    textures = [np.zeros((8, 8, 3), np.uint8)] * len(module.TEXTURES[name])
    return module.scene_views(name, textures)


def test_scenes_span_zoom_rotation_and_viewpoint(posed_scenes):
    for name in posed_scenes.TEXTURES:
        quads, cameras = scene(posed_scenes, name)
        assert len(list(combinations(cameras, 2))) >= 50
        for camera in cameras:  # every quad in front of every camera: each view renders
            for quad in quads:
                assert (quad.corners @ camera.R.T + camera.t)[:, 2].min() > 0.1, (name, camera)

    _, cameras = scene(posed_scenes, "zoom4x")
    distances = [6.0 - c.center[2] for c in cameras]  # to the back wall at z = 6
    assert max(distances) / min(distances) == pytest.approx(4.0, rel=1e-3)

    # In-plane turns between the rolled views: the relative rotation about the optical axis.
    _, cameras = scene(posed_scenes, "roll360")
    turns = [
        rotation_error_deg(np.eye(3), cam1_from_cam0(a, b)[0]) for a, b in combinations(cameras, 2)
    ]
    assert max(turns) > 170 and np.mean(np.array(turns) > 90) > 0.4

    _, cameras = scene(posed_scenes, "view60")
    axes = [c.R[2] for c in cameras]  # viewing directions in the world
    angles = [np.degrees(np.arccos(np.clip(a @ b, -1, 1))) for a, b in combinations(axes, 2)]
    assert max(angles) == pytest.approx(60, abs=1) and min(angles) < 10


def test_rows_come_from_the_registry(posed_scenes):
    assert [(d, n) for d, n in posed_scenes.ROWS if d == "dog"][: len(DESCRIPTORS)] == [
        ("dog", n) for n in DESCRIPTORS
    ]
    assert ("xfeat", "xfeat") in posed_scenes.ROWS and ("dog", "xfeat") in posed_scenes.ROWS
    reason = posed_scenes.skip_reason("nodetector", "sift", "cpu", None)
    assert "detector 'nodetector' is not registered" in reason
    assert "is not registered" in posed_scenes.skip_reason("dog", "nodescriptor", "cpu", None)
    assert posed_scenes.skip_reason("dog", "sift", "cpu", None) is None


@pytest.mark.slow
def test_demo_scene_table_with_every_estimator(tmp_path):
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--results", str(tmp_path), "--scenes", "demo"]
        + ["--descriptors", "sift,xfeat", "--data", str(tmp_path / "absent"), "-q"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    assert "## demo (28 pairs)" in result.stdout
    assert "| sift | " in result.stdout and "poselib AUC@5/10/20" in result.stdout
    if "xfeat" not in DESCRIPTORS:
        assert "xfeat: not run: descriptor 'xfeat' is not registered" in result.stdout
    doc = json.loads((tmp_path / "posed_scenes.json").read_text())
    by_estimator = doc["tables"]["demo"]["sift"]
    assert sorted(by_estimator) == ["opencv", "poselib", "pycolmap"]
    for summary in by_estimator.values():
        assert summary["num_pairs"] == 28 and summary["auc_20deg"] > 0.8
    scenes = json.loads((tmp_path / "scenes.json").read_text())
    assert scenes["demo"]["sift"]["num_pairs"] == 28
