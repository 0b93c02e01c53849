"""The pipeline commands end to end on the rendered posed scene, the defaults their help
documents (the ones each run uses), and their one-line failures on bad input (non-zero
exit, nothing already written lost)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import click
import cv2
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import has_only_colmap3_tables

from giftcli.cli import cli
from giftcli.evaluation.pictures import LABEL_HEIGHT
from giftcli.features.presets import DEFAULT_PRESET, DEFAULT_SETTINGS, PRESETS
from giftcli.io.h5_reading import read_attrs
from giftcli.io.matches_file import read_matches
from giftcli.model.registry import TRAINABLE
from giftcli.training.train_config import TrainConfig

COMMANDS = [
    "extract", "pairs", "match", "import-colmap", "reconstruct", "info", "viz", "pose-eval",
    "bench", "train", "viz matches", "viz keypoints", "bench pck", "bench make-synthetic",
    "bench sweep",
]  # fmt: skip
PAIR_SET = Path(__file__).parent / "data"  # one pair folder: rot90


def gift(*args: str, ok: bool = True, usage: bool = False):
    """Run gift; ``ok=False``: a failure on input (status 1), ``usage=True``: on options (2)."""
    result = CliRunner().invoke(cli, [str(a) for a in args], prog_name="gift")
    if ok and not usage:
        assert result.exit_code == 0, result.output + repr(result.exception)
    else:
        assert result.exit_code == (2 if usage else 1), result.output + repr(result.exception)
        assert result.exception is None or isinstance(result.exception, SystemExit)
        assert "Traceback" not in result.output
    return result


def find_command(command: str) -> click.Command:
    """The command ``gift COMMAND`` runs (``bench pck``: a subcommand)."""
    cmd: click.Command = cli
    for name in command.split():
        cmd = cmd.get_command(click.Context(cmd), name)
    return cmd


def documented_default(command: str, option: str) -> str:
    """The default that ``gift COMMAND --help`` prints for ``option`` (``bench pck``: a
    subcommand), as ``[default: X]`` or ``(default: X)``."""
    cmd = find_command(command)
    param = next(p for p in cmd.params if option in p.opts)
    record = param.get_help_record(click.Context(cmd))
    found = re.search(r"default: ([^\];)]+)", record[1])
    assert found, f"gift {command} {option}: no default in its help: {record[1]!r}"
    return found.group(1)


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command):
    """Every option of every command is in its help, with a help text; old spellings
    (hidden aliases) are not."""
    text = gift(*command.split(), "--help").output
    assert "Usage: gift " + command in text
    options = [p for p in find_command(command).params if isinstance(p, click.Option)]
    for param in options:
        if param.hidden:
            assert all(f"{opt} " not in text for opt in param.opts), param.opts
        else:
            assert param.opts[-1] in text, param.opts
            assert param.help, f"gift {command} {param.opts[-1]}: no help text"


def test_command_list_is_the_commands():
    """``gift --help`` lists each command once, with the summary its own help starts with."""
    text = gift("--help").output
    assert set(COMMANDS) >= set(cli.list_commands(click.Context(cli)))
    for name in cli.list_commands(click.Context(cli)):
        command = find_command(name)
        assert f"  {name} " in text
        assert command.help.startswith(command.short_help), name


def test_every_default_is_the_presets_default():
    """One source of truth: each command's documented default descriptor (and the
    settings extract and pose-eval share) is :data:`DEFAULT_SETTINGS`; ``gift train``'s
    model is the library's (:class:`TrainConfig`: the paper's, whose two stages are what
    ``gift train`` is for; the default descriptor is distilled, ``make train``)."""
    assert PRESETS[DEFAULT_PRESET] == DEFAULT_SETTINGS
    assert documented_default("extract", "--preset") == DEFAULT_PRESET
    for command in ("extract", "pose-eval"):
        assert documented_default(command, "--descriptor") == DEFAULT_SETTINGS.descriptor
    assert documented_default("train", "--model") == TrainConfig().model
    assert DEFAULT_SETTINGS.descriptor in TRAINABLE  # its own weights, from `make train`
    for command in ("extract", "pose-eval"):
        assert documented_default(command, "--detector") == DEFAULT_SETTINGS.detector
        assert documented_default(command, "--max-keypoints") == str(DEFAULT_SETTINGS.max_keypoints)
        assert documented_default(command, "--resize-max") == str(DEFAULT_SETTINGS.resize_max)
    for command in ("bench pck", "bench sweep"):
        first = documented_default(command, "--descriptor").split(", ")[0]
        assert first == DEFAULT_SETTINGS.descriptor, command


def test_extract_uses_its_documented_defaults(posed_scene, random_weights_dir, tmp_path):
    (tmp_path / "one.txt").write_text("view00.png\n")
    feats = tmp_path / "f.h5"
    gift("extract", posed_scene / "images", "-o", feats, "--weights", random_weights_dir,
         "--image-list", tmp_path / "one.txt", "-q")  # fmt: skip
    attrs = read_attrs(feats)
    assert attrs["descriptor"] == documented_default("extract", "--descriptor")
    assert attrs["detector"] == documented_default("extract", "--detector")
    config = json.loads(attrs["detector_config"])
    assert str(config["max_keypoints"]) == documented_default("extract", "--max-keypoints")
    assert str(attrs["resize_max"]) == documented_default("extract", "--resize-max")


def test_bench_uses_its_documented_defaults(random_weights_dir, tmp_path):
    out = tmp_path / "pck.json"
    gift("bench", "pck", PAIR_SET, "--weights", random_weights_dir, "--json", out, "-q")
    doc = json.loads(out.read_text())
    assert ", ".join(doc["summary"]) == documented_default("bench pck", "--descriptor")


def test_train_uses_its_documented_defaults(posed_scene, tmp_path):
    out, run = tmp_path / "w" / "model.pt", tmp_path / "run"
    gift("train", posed_scene / "images", "-o", out, "--run-dir", run, "--stage1-steps", "1",
         "--stage2-steps", "1", "--width", "96", "--height", "72", "--num-points", "16",
         "--batch-size", "1", "-q")  # fmt: skip
    manifest = json.loads((out.parent / "manifest.json").read_text())
    assert list(manifest) == [documented_default("train", "--model")]
    sizes = re.search(r": ([\d.,]+)$", documented_default("train", "--window-sizes")).group(1)
    config = json.loads((run / "config.json").read_text())
    assert config["sample"]["window_sizes"] == [float(v) for v in sizes.split(",")]


def test_from_images_to_a_model_and_pose_errors(posed_scene, tmp_path):
    images = posed_scene / "images"
    feats, pairs, matches = tmp_path / "feats.h5", tmp_path / "pairs.txt", tmp_path / "m.h5"
    gift("extract", images, "-o", feats, "--descriptor", "sift", "--max-keypoints", "600", "-q")
    gift("pairs", feats, "-o", pairs, "--sequential", "2")
    assert len(pairs.read_text().splitlines()) == 4 + 3
    gift("match", feats, "--pairs", pairs, "-o", matches, "--expect-descriptor", "sift", "-q")
    idx, _ = read_matches(matches, "view01.png", "view02.png")
    assert len(idx) > 100 and read_attrs(matches)["descriptor"] == "sift"
    rerun = gift("match", feats, "--pairs", pairs, "-o", matches)
    assert "matched 0 pair(s)" in rerun.output and "skipped 7 already done" in rerun.output

    db, model = tmp_path / "db.db", tmp_path / "model"
    result = gift(
        "import-colmap", feats, matches, "--database", db, "--image-dir", images,
        "--single-camera", "--reconstruct", model,
    )  # fmt: skip
    assert "7 verified pairs" in result.output and "5 of 5 images registered" in result.output
    assert pycolmap.Reconstruction(str(model)).num_reg_images() == 5
    text_model = tmp_path / "text"
    gift(
        "reconstruct",
        "--database",
        db,
        "--image-dir",
        images,
        "--output-dir",
        text_model,
        "--text",
        "-q",
    )
    assert (text_model / "images.txt").is_file()

    out = tmp_path / "pose"
    table = gift("pose-eval", posed_scene, "--output-dir", out, "--features", feats,
                 "--matches", matches, "--pairs", pairs).output  # fmt: skip
    assert "mean rotation error (deg)" in table and "planes" in table
    doc = json.loads((out / "pose_summary.json").read_text())
    assert doc["summaries"]["planes"]["num_pairs"] == 7
    assert doc["summaries"]["planes"]["mean_err_R_deg"] < 1.0
    assert len((out / "pose_pairs.csv").read_text().splitlines()) == 8

    picture = tmp_path / "m.png"
    result = gift("viz", "matches", images, feats, matches, "view01.png", "view02.png", "-o",
                  picture)  # fmt: skip
    assert "inliers" in result.output
    assert cv2.imread(str(picture)).shape == (LABEL_HEIGHT + 240, 320 + 10 + 320, 3)
    gift("viz", "keypoints", images, feats, "view00.png", "-o", tmp_path / "k.png")
    assert cv2.imread(str(tmp_path / "k.png")).shape == (240, 320, 3)


def test_pose_eval_extracts_and_matches_itself(posed_scene, random_weights_dir, tmp_path):
    out = tmp_path / "pose"
    args = ["pose-eval", posed_scene, "--output-dir", out, "--weights", random_weights_dir,
            "--max-keypoints", "150", "--pairs", "consecutive", "-q"]  # fmt: skip
    table = gift(*args).output  # no --descriptor: the documented default
    assert "planes" in table
    default = documented_default("pose-eval", "--descriptor")
    features = out / f"features-{default}.h5"
    assert features.is_file() and (out / f"matches-{default}.h5").is_file()
    assert read_attrs(features)["descriptor"] == default
    assert str(read_attrs(features)["resize_max"]) == documented_default(
        "pose-eval", "--resize-max"
    )
    doc = json.loads((out / "pose_summary.json").read_text())
    assert doc["summaries"]["planes"]["num_pairs"] == 4 and doc["settings"]["descriptor"] == default
    gift(*args)  # a rerun reuses the features and matches
    other = [a if a != "150" else "100" for a in args]
    result = gift(*other, ok=False)
    assert "detector_config" in result.output and "--overwrite" in result.output


def test_extract_and_match_inside_a_colmap_database(posed_scene, random_weights_dir, tmp_path):
    images, db = posed_scene / "images", tmp_path / "db.db"
    gift("extract", images, "--database", db, "--weights", random_weights_dir,
         "--descriptor", "gift", "--max-keypoints", "200", "-q")  # fmt: skip
    assert has_only_colmap3_tables(db)  # a new database: schema 3
    result = gift("match", "--database", db, "-o", tmp_path / "m.h5", "--expect-descriptor", "gift")
    assert "matched 10 pair(s)" in result.output
    assert has_only_colmap3_tables(db)  # what pycolmap added is gone again
    with pycolmap.Database.open(str(db)) as database:
        assert database.num_matched_image_pairs() == 10
    again = gift("match", "--database", db)
    assert "skipped 10 already done" in again.output
    wrong = gift("match", "--database", db, "--expect-descriptor", "sift", ok=False)
    assert "holds 'gift' descriptors, expected 'sift'" in wrong.output


def test_bad_input_fails_in_one_line_and_keeps_outputs(posed_scene, scene_matches, tmp_path):
    features, matches = scene_matches
    kept = tmp_path / "m.h5"
    shutil.copy(matches, kept)
    before = kept.read_bytes()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("view00.png ghost.png\nphantom.png view01.png\n")
    result = gift("match", features, "--pairs", pairs, "-o", kept, ok=False)
    assert "2 image(s) not in" in result.output and "ghost.png, phantom.png" in result.output
    result = gift("match", features, "-o", kept, "--expect-descriptor", "gift", ok=False)
    assert "holds 'sift' descriptors, expected 'gift'" in result.output
    result = gift("match", features, "-o", kept, "--ratio", "0.8", ok=False)
    assert "matcher_config" in result.output and "--overwrite" in result.output
    assert kept.read_bytes() == before

    db = tmp_path / "db.db"
    db.write_bytes(b"precious")
    result = gift("import-colmap", features, matches, "--database", db, ok=False)
    assert "already exists" in result.output and db.read_bytes() == b"precious"
    gift("match", usage=True)
    result = gift("match", features, "-o", tmp_path / "new.h5", "--colmap-schema", "3", usage=True)
    assert "--colmap-schema needs --database" in result.output
    assert (
        "would overwrite the features" in gift("match", features, "-o", features, ok=False).output
    )
    gift("pairs", features, "-o", pairs, "--exhaustive", "--sequential", "2", usage=True)
    result = gift(
        "pose-eval", posed_scene, "--output-dir", tmp_path / "p", "--pairs", "sometimes", usage=True
    )
    assert "neither all nor consecutive nor a file" in result.output
    result = gift(
        "pose-eval", posed_scene, "--output-dir", tmp_path / "p", "--matches", matches, usage=True
    )
    assert "--matches needs the --features" in result.output
    for given in ([], ["--matches", matches]):  # features made with another descriptor
        result = gift("pose-eval", posed_scene, "--output-dir", tmp_path / "p", "--features",
                      features, *given, "--descriptor", "gift-dw", ok=False)  # fmt: skip
        assert f"{features}: holds 'sift' descriptors, expected 'gift-dw'" in result.output
        assert not list((tmp_path / "p").glob("*.h5")) and not list((tmp_path / "p").glob("*.json"))
    result = gift("viz", "keypoints", posed_scene / "images", features, "nope.png", "-o",
                  tmp_path / "k.png", ok=False)  # fmt: skip
    assert "no features for image 'nope.png'" in result.output
    result = gift("reconstruct", "--database", features, "--image-dir", posed_scene,
                  "--output-dir", tmp_path / "r", ok=False)  # fmt: skip
    assert "Error:" in result.output
