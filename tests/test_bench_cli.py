"""``gift bench``: make-synthetic, pck and sweep end to end on tiny images."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import make_texture, write_image

from giftcli.cli import cli
from giftcli.data.homography_pairs import format_homography, load_pairs
from giftcli.evaluation.sweeps import SweepResult


def run(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture
def image_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "images"
    for i in range(3):
        write_image(folder / f"im{i}.png", make_texture(150, 200, seed=20 + i))
    return folder


@pytest.fixture
def synthetic_set(tmp_path: Path, image_dir: Path) -> Path:
    out = tmp_path / "set"
    result = run(
        "bench", "make-synthetic", image_dir, "--output-dir", out, "--split", "illum",
        "--split", "er", "--num-pairs", "2", "--size", "160x120", "-q",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out


def test_help_lists_the_subcommands() -> None:
    result = run("bench", "--help")
    assert result.exit_code == 0
    for name in ("pck", "make-synthetic", "sweep"):
        assert name in result.output


def test_make_synthetic_writes_the_pair_folders(synthetic_set: Path) -> None:
    pairs = load_pairs(synthetic_set)
    assert [p.name for p in pairs] == [
        "er/0000/1-2",
        "er/0001/1-2",
        "illum/0000/1-2",
        "illum/0001/1-2",
    ]
    assert cv2.imread(str(pairs[0].image1)).shape == (120, 160, 3)


def test_pck_prints_the_table_and_writes_json(synthetic_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "pck.json"
    result = run("bench", "pck", synthetic_set, "--descriptor", "sift", "--json", out, "-q")
    assert result.exit_code == 0, result.output
    assert "| split | pairs | sift |" in result.output
    assert "| illum | 2 |" in result.output and "| er | 2 |" in result.output
    data = json.loads(out.read_text())
    assert set(data["summary"]["sift"]) == {"illum", "er", "all"}
    assert data["config"]["detector"] == {
        "name": "dog",
        "max_keypoints": 1024,
        "contrast_threshold": 0.01,
        "one_per_location": False,
    }
    assert len(data["pairs"]) == 4


def test_pck_goes_on_without_missing_weights(
    synthetic_set: Path, tmp_path: Path, random_weights_dir: Path
) -> None:
    empty = tmp_path / "no-weights"
    empty.mkdir()
    result = run("bench", "pck", synthetic_set, "--descriptor", "gift", "--descriptor", "sift",
                 "--weights", empty, "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "| split | pairs | gift | sift |" in result.output
    assert "- gift: not run: no weights for 'gift'" in result.output
    # with weights the learned descriptor runs (random weights: any value, but a number)
    result = run("bench", "pck", synthetic_set, "--descriptor", "vcnn", "--weights",
                 random_weights_dir, "--device", "cpu", "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "not run" not in result.output and "| **all** | 4 |" in result.output


def test_pck_fails_cleanly(tmp_path: Path, synthetic_set: Path) -> None:
    result = run("bench", "pck", tmp_path / "nowhere")
    assert result.exit_code == 1
    assert result.output.strip() == f"Error: {tmp_path / 'nowhere'}: not a directory"
    empty = tmp_path / "no-weights"
    empty.mkdir()
    result = run("bench", "pck", synthetic_set, "--descriptor", "gift", "--weights", empty)
    assert result.exit_code == 1 and "no descriptor could be loaded" in result.output
    (synthetic_set / "er" / "0001" / "H_1_2").write_text("1 0 0\n")
    result = run("bench", "pck", synthetic_set, "--descriptor", "sift", "-q")
    assert result.exit_code == 1
    assert "er/0001/H_1_2: expected a 3x3 homography" in result.output
    assert "Traceback" not in result.output


def test_dense_mode_uses_grid_keypoints(tmp_path: Path) -> None:
    folder = tmp_path / "dense" / "p"
    image = make_texture(120, 160, seed=3)
    write_image(folder / "1.png", image)
    write_image(folder / "2.png", image)
    (folder / "H_1_2").write_text(format_homography(np.eye(3)))
    out = tmp_path / "dense.json"
    result = run("bench", "pck", tmp_path / "dense", "--descriptor", "sift", "--detector", "grid",
                 "--grid-step", "16", "--json", out, "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["config"]["detector"] == {"name": "grid", "grid_step": 16, "grid_size": 16.0}
    record = data["pairs"][0]
    assert record["num_keypoints"] == [10 * 7, 10 * 7]  # every 16 px in 160x120
    assert record["pck"]["pck@5"] == 1.0


def test_make_synthetic_from_pairs(synthetic_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "es-of-set"
    result = run("bench", "make-synthetic", synthetic_set / "illum", "--output-dir", out,
                 "--from-pairs", "--split", "es", "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert [p.name for p in load_pairs(out)] == ["es/0000/1-2", "es/0001/1-2"]
    result = run("bench", "make-synthetic", synthetic_set / "illum", "--output-dir", out,
                 "--from-pairs", "--split", "es", "-q")  # fmt: skip
    assert result.exit_code == 1 and "already exists" in result.output


def test_make_synthetic_bad_input(tmp_path: Path) -> None:
    (tmp_path / "none").mkdir()
    result = run("bench", "make-synthetic", tmp_path / "none", "--output-dir", tmp_path / "out")
    assert result.exit_code == 1 and "no images found" in result.output
    result = run(
        "bench",
        "make-synthetic",
        tmp_path / "none",
        "--output-dir",
        tmp_path / "o",
        "--size",
        "big",
    )
    assert result.exit_code == 2 and "expected WxH" in result.output


def test_sweep_writes_csv_and_plot(image_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweeps"
    result = run("bench", "sweep", image_dir, "--output-dir", out, "--descriptor", "sift",
                 "--num-images", "2", "--rotations", "0,90", "--scales", "1,2", "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "| rotation | pairs | sift |" in result.output and "| 0 | 2 | 100.0 |" in result.output
    rows = list(csv.DictReader((out / "sweep_rotation.csv").open()))
    assert [(r["descriptor"], float(r["rotation"])) for r in rows] == [("sift", 0), ("sift", 90)]
    assert float(rows[0]["pck@5"]) == 1.0 and rows[0]["pairs"] == "2"
    for kind in ("rotation", "scale"):
        assert (out / f"sweep_{kind}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = run("bench", "sweep", image_dir, "--output-dir", out, "--scales", "0,1")
    assert result.exit_code == 2 and "must be positive" in result.output


def test_a_sweep_plot_tells_eleven_descriptors_apart() -> None:
    """Every line has its own colour and marker (the default cycle has ten colours), and
    the legend sits beside the axes, where it hides no line."""
    names = [f"d{i}" for i in range(11)]
    result = SweepResult("rotation", (0.0, 90.0), (5.0,), names, {n: [[], []] for n in names})
    fig = result.figure()
    ax = fig.axes[0]
    styles = {(line.get_color(), line.get_marker()) for line in ax.get_lines()}
    assert len(ax.get_lines()) == 11 and len(styles) == 11
    renderer = fig.canvas.get_renderer()
    legend = ax.get_legend().get_window_extent(renderer)
    assert legend.x0 >= ax.get_window_extent(renderer).x1
    assert result.plot_png()[:8] == b"\x89PNG\r\n\x1a\n"
