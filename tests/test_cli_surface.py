"""The user's surface: start-up without torch, one option vocabulary with the old
spellings as deprecated aliases, cameras set where a database is created, `gift info`."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from giftcli.cli import cli
from giftcli.io.file_summary import summarize

SIFT = ["--descriptor", "sift", "--max-keypoints", "200", "-q"]
DEPRECATED = "is now"


def gift(*args: object):
    return CliRunner().invoke(cli, [str(a) for a in args], prog_name="gift")


def modules_loaded(*args: object) -> set[str]:
    """The top-level modules loaded by running ``gift ARGS`` in a fresh interpreter."""
    code = (
        "import sys\n"
        "from giftcli.cli import cli\n"
        f"cli.main({[str(a) for a in args]!r}, prog_name='gift', standalone_mode=False)\n"
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return set(done.stdout.split()[-1000:])


def test_help_and_light_commands_start_without_torch(scene_matches, tmp_path):
    """``gift --help`` and the commands that run no network never import torch
    (reconstruct runs through pycolmap alone too: tested where it maps)."""
    features, matches = scene_matches
    pairs = tmp_path / "pairs.txt"
    for args in (
        ["--help"],
        ["--version"],
        ["pairs", features, "-o", pairs, "-q"],
        ["info", features],
        ["info", "--json", matches],
        ["import-colmap", features, matches, "--database", tmp_path / "db.db", "-q"],
        ["reconstruct", "--help"],
    ):
        assert "torch" not in modules_loaded(*args), args
    assert pairs.read_text().count("\n") == 10  # 5 images: every pair
    assert "torch" in modules_loaded("extract", "--help")  # the check can fail


def test_database_is_one_option_and_colmap_db_its_old_name(posed_scene, tmp_path):
    """extract and match say ``--database``; ``--colmap-db`` still works, with a
    deprecation line, and gives the same database; both at once is a usage error."""
    images = posed_scene / "images"
    new, old = tmp_path / "new.db", tmp_path / "old.db"
    assert gift("extract", images, "--database", new, *SIFT).exit_code == 0
    result = gift("extract", images, "--colmap-db", old, *SIFT)
    assert result.exit_code == 0, result.output
    assert "--colmap-db is now --database" in result.output
    assert summarize(new)["keypoints"] == summarize(old)["keypoints"] > 0
    both = gift("extract", images, "--database", new, "--colmap-db", old, *SIFT)
    assert both.exit_code == 2 and "give one of them" in both.output
    assert gift("match", "--database", new, "-q").exit_code == 0
    assert summarize(new)["matched_pairs"] == 10


def test_reconstruct_database_option_and_old_positional(scene_matches, posed_scene, tmp_path):
    features, matches = scene_matches
    db = tmp_path / "db.db"
    images = posed_scene / "images"
    assert gift("import-colmap", features, matches, "--database", db, "-q").exit_code == 0
    ok = gift(
        "reconstruct", "--database", db, "--image-dir", images, "--output-dir", tmp_path / "a"
    )
    assert ok.exit_code == 0, ok.output
    assert DEPRECATED not in ok.output
    old = gift("reconstruct", db, "--image-dir", images, "-o", tmp_path / "b", "-q")
    assert old.exit_code == 0, old.output
    assert old.output.count(DEPRECATED) == 2  # the positional and -o
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(
        p.name for p in (tmp_path / "b").iterdir()
    )
    missing = gift("reconstruct", "--image-dir", images, "--output-dir", tmp_path / "c")
    assert missing.exit_code == 2 and "Missing option '--database'" in missing.output


def test_thresholds_are_named_by_what_they_bound(scene_matches, posed_scene, tmp_path):
    """pose-eval's ``--threshold`` is ``--pose-max-error``; the old name gives the same run."""
    features, matches = scene_matches
    args = ["--features", features, "--matches", matches, "--pairs", "consecutive", "-q"]
    new = gift(
        "pose-eval", posed_scene, "--output-dir", tmp_path / "n", "--pose-max-error", 2, *args
    )
    old = gift("pose-eval", posed_scene, "-o", tmp_path / "o", "--threshold", 2, *args)
    assert new.exit_code == 0 and old.exit_code == 0, old.output
    assert old.output.count(DEPRECATED) == 2 and DEPRECATED not in new.output
    summary = [json.loads((tmp_path / d / "pose_summary.json").read_text()) for d in "no"]
    assert summary[0] == summary[1]


def test_extract_makes_the_cameras_it_is_told(posed_scene, tmp_path):
    """``--single-camera`` and ``--intrinsics`` on extract, as on import-colmap."""
    images = posed_scene / "images"
    single = tmp_path / "single.db"
    assert gift("extract", images, "--database", single, "--single-camera", *SIFT).exit_code == 0
    with contextlib.closing(sqlite3.connect(single)) as con:
        assert con.execute("SELECT COUNT(*) FROM cameras").fetchone()[0] == 1
        assert con.execute("SELECT COUNT(DISTINCT camera_id) FROM images").fetchone()[0] == 1
    names = sorted(p.name for p in images.iterdir())
    known = tmp_path / "cameras.txt"
    known.write_text(f"{names[0]} PINHOLE 320 240 300 301 160 120\n")
    known_db = tmp_path / "known.db"
    args = ["--database", known_db, "--intrinsics", known, "--camera-model", "SIMPLE_PINHOLE"]
    assert gift("extract", images, *args, *SIFT).exit_code == 0
    with contextlib.closing(sqlite3.connect(known_db)) as con:
        rows = con.execute(
            "SELECT i.name, c.model, c.params FROM images i JOIN cameras c USING (camera_id)"
        ).fetchall()
    params = {name: (model, np.frombuffer(p, np.float64).tolist()) for name, model, p in rows}
    assert params[names[0]] == (1, [300.0, 301.0, 160.0, 120.0])  # 1: PINHOLE
    assert all(params[n][0] == 0 for n in names[1:])  # 0: SIMPLE_PINHOLE
    wrong = tmp_path / "wrong.txt"
    wrong.write_text(f"{names[0]} PINHOLE 640 480 300 300 320 240\n")
    result = gift("extract", images, "--database", tmp_path / "w.db", "--intrinsics", wrong, *SIFT)
    assert result.exit_code == 1
    assert f"{wrong}: {names[0]} is 640x480 there, but the image is 320x240" in result.output
    alone = gift("extract", images, "-o", tmp_path / "f.h5", "--single-camera", *SIFT)
    assert alone.exit_code == 2 and "--single-camera needs --database" in alone.output


def test_single_camera_refuses_a_second_size(posed_scene, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((posed_scene / "images").iterdir())[:2]:
        (images / p.name).write_bytes(p.read_bytes())
    import cv2

    first = sorted(images.iterdir())[0]
    cv2.imwrite(str(first), cv2.resize(cv2.imread(str(first)), (240, 180)))
    result = gift("extract", images, "--database", tmp_path / "d.db", "--single-camera", *SIFT)
    assert result.exit_code == 1
    assert "--single-camera needs one image size" in result.output


def test_info_counts_what_the_files_hold(scene_matches, tmp_path):
    """gift info's counts are those of the datasets, for all three kinds of file."""
    features, matches = scene_matches
    with h5py.File(features) as f:
        counts = sorted(len(f[n]["keypoints"]) for n in f)
    with h5py.File(matches) as f:
        per_pair = [
            int((f[a][b]["matches0"][()] >= 0).sum()) for a in f for b in f[a]
        ]  # fmt: skip
    got = json.loads(gift("info", "--json", features).output)
    assert got["kind"] == "features" and got["images"] == 5
    assert got["keypoints"] == sum(counts)
    assert got["keypoints_per_image"] == {
        "min": counts[0],
        "median": float(np.median(counts)),
        "max": counts[-1],
    }
    assert got["provenance"]["descriptor"] == "sift"
    got = json.loads(gift("info", "--json", matches).output)
    assert got["kind"] == "matches" and got["pairs"] == len(per_pair) == 10
    assert got["matches"] == sum(per_pair)
    assert got["matches_per_pair"]["max"] == max(per_pair)
    assert got["pairs_with_keypoint_digests"] == 10
    db = tmp_path / "db.db"
    assert gift("import-colmap", features, matches, "--database", db, "-q").exit_code == 0
    got = json.loads(gift("info", "--json", db).output)
    assert got["kind"] == "colmap database" and got["images"] == got["cameras"] == 5
    assert got["keypoints"] == sum(counts) and got["matches"] == sum(per_pair)
    assert 0 < got["inliers"] <= got["matches"]
    text = gift("info", db).output
    assert f"keypoints: {sum(counts)}" in text and "descriptor: sift" in text


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"just text\n", "neither HDF5 (features, matches) nor SQLite (COLMAP database)"),
        (b"SQLite format 3\x00" + bytes(100), "not a COLMAP database"),
    ],
)
def test_info_refuses_what_it_cannot_read(tmp_path, content, problem):
    path = tmp_path / "thing.bin"
    path.write_bytes(content)
    result = gift("info", path)
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: {path}: ") and problem in result.output
    assert result.output.count("\n") == 1


def test_info_refuses_an_empty_hdf5(tmp_path):
    path = tmp_path / "empty.h5"
    h5py.File(path, "w").close()
    result = gift("info", path)
    assert result.exit_code == 1 and "no image or pair groups" in result.output


def test_summary_is_plain_json(scene_matches):
    features, _ = scene_matches
    assert json.loads(json.dumps(summarize(Path(features))))["images"] == 5


def test_extract_summary_names_the_output_and_its_keypoints(posed_scene, tmp_path):
    out = tmp_path / "f.h5"
    result = gift("extract", posed_scene / "images", "-o", out, *SIFT[:-1])
    assert result.exit_code == 0, result.output
    counts = summarize(out)["keypoints_per_image"]
    assert (
        f"{out}: 5 image(s), sift descriptors on dog keypoints, {counts['median']:g} per image "
        f"({counts['min']}-{counts['max']})"
    ) in result.output
