"""``gift train`` end to end on tiny images: weights, manifest, provenance, kill + resume."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import describe, make_texture, torch_threads

from giftcli.cli import cli
from giftcli.model.precision import cpu_has_native_bf16
from giftcli.model.weights import load_model, sha256_file

WINDOW_ARGS = ["--window-reference-size", "2.5", "--window-sizes", "2,20"]
TINY = ["--width", "96", "--height", "72", "--num-points", "16", "--batch-size", "1", "-q"]


@pytest.fixture(scope="module")
def train_images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train_images")
    for i in range(3):
        cv2.imwrite(str(root / f"img{i}.png"), make_texture(120, 160, seed=10 + i)[:, :, ::-1])
    (root / "held_out.png").write_bytes((root / "img0.png").read_bytes())
    return root


def _train(args: list[str]) -> None:
    result = CliRunner().invoke(cli, ["train", *args, *TINY], catch_exceptions=False)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    ("model", "window"),
    [("gift", None), ("gift-dw", "detector"), ("gift-dw", "scale"), ("vcnn", None)],
)
def test_train_writes_loadable_weights_and_provenance(
    train_images, tmp_path, model, window
) -> None:
    (tmp_path / "exclude.txt").write_text("# held out for validation\n\nheld_out.png\n")
    out = tmp_path / "w" / f"{model}.pt"
    _train(
        [
            str(train_images),
            "-o",
            str(out),
            "--model",
            model,
            "--run-dir",
            str(tmp_path / "run"),
            "--stage1-steps",
            "2",
            "--stage2-steps",
            "2",
            "--exclude-list",
            str(tmp_path / "exclude.txt"),
            "--motion",
            "wide-half",
            *([*WINDOW_ARGS, "--window", window] if window else []),
        ]
    )
    loaded, sha = load_model(model, "cpu", out.parent)
    manifest = json.loads((out.parent / "manifest.json").read_text())
    assert manifest[model]["sha256"] == sha
    assert manifest[model]["trained"]["num_images"] == 3
    info = json.loads(out.with_suffix(".train.json").read_text())
    assert not any("held_out" in p for p in info["data_list"])
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["sample"]["modes"]["rotate_wide"] == pytest.approx(0.25)
    if model == "gift-dw":  # the run's window settings reach the manifest and the config
        assert manifest[model]["settings"]["window"]["reference_size"] == 2.5
        assert loaded.settings.window.reference_size == 2.5
        assert loaded.settings.window.mode == window
        assert config["changes"]["window_mode"] == window
        assert config["sample"]["window_sizes"] == [2.0, 20.0]
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert len(log) == 1 + 4  # header + 2 + 2 steps (vcnn: 4 steps of one stage)
    rng = np.random.default_rng(0)
    img = make_texture(72, 96, seed=1)
    desc = describe(loaded, img, rng.uniform(5, 60, (10, 2)))
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)


def test_stage2_from_a_stage1_file_keeps_that_extractor_and_records_its_hash(
    train_images, tmp_path
) -> None:
    _train(
        [
            str(train_images),
            "--model",
            "gift",
            "--stage1-steps",
            "1",
            "--stage2-steps",
            "0",
            "-o",
            str(tmp_path / "a" / "gift.pt"),
            "--run-dir",
            str(tmp_path / "run_a"),
        ]
    )
    stage1 = tmp_path / "run_a" / "stage1-extractor.pt"
    out = tmp_path / "b" / "gift-r.pt"
    _train(
        [
            str(train_images),
            "--model",
            "gift-r",
            "--stage1-from",
            str(stage1),
            "--stage2-steps",
            "1",
            "-o",
            str(out),
            "--run-dir",
            str(tmp_path / "run_b"),
        ]
    )
    trained = json.loads((out.parent / "manifest.json").read_text())["gift-r"]["trained"]
    assert trained["stage1_from"] == str(stage1)
    assert trained["stage1_sha256"] == sha256_file(stage1)
    loaded, _ = load_model("gift-r", "cpu", out.parent)
    expected = torch.load(stage1, map_location="cpu", weights_only=True)["model"]
    for name, tensor in loaded.extractor.state_dict().items():
        torch.testing.assert_close(tensor, expected[name], rtol=0, atol=0)


@pytest.fixture
def threads(request):
    """Run the test (and its subprocesses) with ``request.param`` intra-op threads."""
    with torch_threads(request.param):
        yield request.param


@pytest.mark.parametrize(
    ("precision", "threads"),
    [
        ("fp32", 1),
        # emulated bf16 (no AVX-512-BF16 or AMX) takes minutes: then in `make test-slow`
        pytest.param("bf16", 1, marks=[] if cpu_has_native_bf16() else [pytest.mark.slow]),
        ("fp32", 2),
    ],
    indirect=["threads"],
)
def test_train_killed_and_resumed_gives_the_same_weights(
    train_images, tmp_path, precision, threads
):
    common = [
        str(train_images),
        "--precision",
        precision,
        "--model",
        "gift",
        "--stage1-steps",
        "4",
        "--stage2-steps",
        "1",
        "--checkpoint-every",
        "1",
    ]
    straight = tmp_path / "a" / "gift.pt"
    _train([*common, "-o", str(straight), "--run-dir", str(tmp_path / "run_a")])

    resumed = tmp_path / "b" / "gift.pt"
    run_b = tmp_path / "run_b"
    cmd = [
        sys.executable,
        "-m",
        "giftcli",
        "train",
        *common,
        "-o",
        str(resumed),
        "--run-dir",
        str(run_b),
        *TINY,
    ]
    proc = subprocess.Popen(cmd)
    log = run_b / "log.csv"
    deadline = time.time() + 120
    while time.time() < deadline:
        if log.exists() and len(log.read_text().splitlines()) >= 4:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not resumed.exists(), "the run finished before it was killed"
    _train([*common, "-o", str(resumed), "--run-dir", str(run_b), "--resume"])
    sha = {
        p: json.loads((p.parent / "manifest.json").read_text())["gift"]["sha256"]
        for p in (straight, resumed)
    }
    assert sha[straight] == sha[resumed]
    assert json.loads((run_b / "config.json").read_text())["precision"] == precision
    steps = [line.split(",")[:2] for line in log.read_text().splitlines()[1:]]
    assert steps == [["stage1", str(i)] for i in range(1, 5)] + [["stage2", "1"]]


@pytest.mark.parametrize("option", [["--window", "scale"], ["--window-depth", "9"]])
def test_train_refuses_window_options_for_fixed_windows(train_images, tmp_path, option) -> None:
    run = tmp_path / "run"
    args = [str(train_images), "-o", str(tmp_path / "w.pt"), "--run-dir", str(run)]
    result = CliRunner().invoke(cli, ["train", *args, "--model", "gift", *option, *TINY])
    assert result.exit_code == 2, result.output
    assert "--model gift: gift has fixed group windows" in result.output
    assert not run.exists() and not (tmp_path / "w.pt").exists()


def test_train_refuses_a_centre_share_for_a_model_without_embedder(train_images, tmp_path) -> None:
    args = [str(train_images), "-o", str(tmp_path / "w.pt"), "--model", "vcnn"]
    result = CliRunner().invoke(cli, ["train", *args, "--centre-share", "0.5", *TINY])
    assert result.exit_code == 2, result.output
    assert "--model vcnn: vcnn has no group embedder" in result.output
    assert not (tmp_path / "w.pt").exists()


@pytest.mark.parametrize("sizes", ["2", "3,2", "a,b", "0,4"])
def test_train_refuses_bad_window_sizes(train_images, tmp_path, sizes) -> None:
    args = [str(train_images), "-o", str(tmp_path / "w.pt"), "--model", "gift-dw"]
    result = CliRunner().invoke(cli, ["train", *args, "--window-sizes", sizes, *TINY])
    assert result.exit_code == 1 and "--window-sizes" in result.output
    assert not (tmp_path / "w.pt").exists()


def test_resume_refuses_other_settings_or_images(train_images, tmp_path) -> None:
    run = tmp_path / "run"
    common = [str(train_images), "-o", str(tmp_path / "w.pt"), "--run-dir", str(run)]
    steps = ["--stage1-steps", "1", "--stage2-steps", "0"]
    _train([*common, *steps])
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    (tmp_path / "two.txt").write_text("img0.png\nimg1.png\n")
    for change, expected in (
        (["--seed", "1"], "seed: 0 -> 1"),
        (["--image-list", str(tmp_path / "two.txt")], "another list of training images"),
    ):
        result = CliRunner().invoke(cli, ["train", *common, *steps, *change, "--resume", *TINY])
        assert result.exit_code == 1, result.output
        assert "cannot resume" in result.output and expected in result.output
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    _train([*common, *steps, "--resume"])  # the same command still resumes


def test_resume_takes_another_precision_and_settings_added_since(train_images, tmp_path) -> None:
    run = tmp_path / "run"
    common = [str(train_images), "-o", str(tmp_path / "w.pt"), "--run-dir", str(run)]
    steps = ["--stage1-steps", "2", "--stage2-steps", "0", "--precision", "fp32"]
    _train([*common, *steps])
    # A run folder from before the half-octave settings existed: no such keys.
    config = json.loads((run / "config.json").read_text())
    del config["changes"]["window_scale_step"], config["changes"]["window_depth"]
    (run / "config.json").write_text(json.dumps(config, indent=2))
    result = CliRunner().invoke(cli, ["train", *common, *steps, "--resume", *TINY])
    assert result.exit_code == 0, result.output
    # A compute setting may change (bf16 started where the CPU has bf16 units), said so.
    bf16 = [*steps[:-1], "bf16"]
    result = CliRunner().invoke(cli, ["train", *common, *bf16, "--resume", *TINY])
    assert result.exit_code == 0, result.output
    assert "resumed with precision bf16 (started with fp32)" in result.output
    assert "not be bit-identical" in result.output
    assert json.loads((run / "config.json").read_text())["precision"] == "bf16"
