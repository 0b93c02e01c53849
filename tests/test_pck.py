"""PCK on hand-made cases where the right answer is known exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_texture, write_image

from giftcli.data.homography_pairs import HomographyPair
from giftcli.evaluation.pck import evaluate_pck, score_pair
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DoGDetector
from giftcli.matching.mutual_nn import nearest_neighbours
from giftcli.types import Features, Keypoints

SIZE = (200, 150)


def keypoints(xy: np.ndarray) -> Keypoints:
    n = len(xy)
    return Keypoints(
        np.asarray(xy, np.float32),
        np.ones(n, np.float32),
        np.full(n, 8.0, np.float32),
        np.zeros(n, np.float32),
        np.zeros(n, np.int32),
    )


def unit_rows(n: int, dim: int = 32, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def described(xy: np.ndarray, desc: np.ndarray, size=SIZE) -> dict[str, Features]:
    kps = keypoints(xy)
    return {"d": Features(kps.xy, desc, kps.scores, size)}


def grid_points(n_x: int = 8, n_y: int = 6, step: float = 20.0, origin=(30.0, 25.0)) -> np.ndarray:
    xs, ys = np.meshgrid(origin[0] + step * np.arange(n_x), origin[1] + step * np.arange(n_y))
    return np.stack([xs.ravel(), ys.ravel()], -1)


def translation(tx: float, ty: float = 0.0) -> np.ndarray:
    return np.array([[1.0, 0, tx], [0, 1, ty], [0, 0, 1]])


def test_identity_with_distinct_descriptors_is_perfect() -> None:
    xy, desc = grid_points(), unit_rows(48)
    score = score_pair(described(xy, desc), described(xy, desc), np.eye(3))["d"]
    assert score.num_valid == (48, 48)
    assert score.correct0to1 == score.correct1to0 == (48, 48, 48)
    assert score.pck((1, 2, 5)) == {"pck@1": 1.0, "pck@2": 1.0, "pck@5": 1.0}


def test_known_offsets_break_exactly_the_expected_share() -> None:
    """Four groups of 12 true matches detected 0, 1.5, 3 and 6 px off the projection."""
    xy0, desc = grid_points(), unit_rows(48, seed=1)
    H = translation(10.0, 4.0)
    offset = np.repeat([0.0, 1.5, 3.0, 6.0], 12)
    xy1 = xy0 + [10.0, 4.0] + np.column_stack([offset, np.zeros(48)])
    score = score_pair(described(xy0, desc), described(xy1, desc), H)["d"]
    assert score.num_valid == (48, 48)
    # < 1 px: group 0; < 2 px: groups 0-1; < 5 px: groups 0-2
    assert score.correct0to1 == score.correct1to0 == (12, 24, 36)
    assert score.pck((1, 2, 5)) == {"pck@1": 0.25, "pck@2": 0.5, "pck@5": 0.75}


def test_only_keypoints_projecting_inside_the_other_image_count() -> None:
    xy, desc = grid_points(), unit_rows(48, seed=2)  # x = 30, 50, ..., 170 in a 200 px image
    H = translation(100.0)
    # image 1 holds the true matches where they land inside it, plus keypoints at its left
    # edge whose sources would lie left of image 0
    inside1 = (xy[:, 0] + 100) < SIZE[0] - 0.5
    xy1 = np.vstack([xy[inside1] + [100, 0], [[5.0, 40.0], [20.0, 60.0]]])
    desc1 = np.vstack([desc[inside1], unit_rows(2, seed=3)])
    score = score_pair(described(xy, desc), described(xy1, desc1), H)["d"]
    assert inside1.sum() == 24  # x = 30..90 -> 130..190
    assert score.num_keypoints == (48, 26)
    assert score.num_valid == (24, 24)  # the two edge keypoints of image 1 are not valid
    assert score.correct0to1 == score.correct1to0 == (24, 24, 24)


def test_both_directions_are_averaged() -> None:
    """0 -> 1 is perfect; from 1 -> 0 half the keypoints are decoys that match wrongly."""
    xy0, desc0 = grid_points(), unit_rows(48, seed=4)
    rng = np.random.default_rng(5)
    decoys = desc0 + 0.01 * rng.normal(size=desc0.shape).astype(np.float32)
    decoys /= np.linalg.norm(decoys, axis=1, keepdims=True)
    decoy_xy = np.column_stack([np.full(48, 190.0), np.linspace(5, 145, 48)])  # far from twins
    xy1 = np.vstack([xy0, decoy_xy])
    desc1 = np.vstack([desc0, decoys])
    score = score_pair(described(xy0, desc0), described(xy1, desc1), np.eye(3))["d"]
    assert score.num_valid == (48, 96)
    assert score.correct0to1 == (48, 48, 48)  # each keypoint's exact twin beats its decoy
    assert score.correct1to0 == (48, 48, 48)  # 48 of 96: the decoys land on their twins
    assert score.pck((1, 2, 5)) == {"pck@1": 0.75, "pck@2": 0.75, "pck@5": 0.75}


def test_no_valid_keypoints_is_unscored_not_zero() -> None:
    xy, desc = grid_points(), unit_rows(48, seed=6)
    empty = described(np.zeros((0, 2)), np.zeros((0, 32), np.float32))
    for a, b in ((empty, described(xy, desc)), (described(xy, desc), empty)):
        score = score_pair(a, b, np.eye(3))["d"]
        assert not score.scored and score.pck((1, 2, 5)) is None
    # all keypoints project outside: also unscored
    score = score_pair(described(xy, desc), described(xy, desc), translation(500))["d"]
    assert score.num_valid == (0, 0) and score.pck((5,)) is None


@pytest.mark.parametrize("block", [8, 1 << 22])
def test_nearest_neighbours_is_exact_l2(block: int) -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(17, 8)), rng.normal(size=(23, 8)) * rng.uniform(0.5, 2, (23, 1))
    brute = np.argmin(((a[:, None] - b[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(nearest_neighbours(a, b, block), brute)


class CountingSIFT:
    """SIFT that counts how many images it describes."""

    name = "sift"

    def __init__(self) -> None:
        self.inner = load_descriptor("sift")
        self.calls = 0

    def describe(self, image: np.ndarray, kps: Keypoints) -> np.ndarray:
        self.calls += 1
        return self.inner.describe(image, kps)


def test_evaluate_pck_end_to_end(tmp_path: Path, random_weights_dir: Path) -> None:
    """Identity pairs score 100% for SIFT and a random VCNN; a blank image is reported."""
    textured = write_image(tmp_path / "seq" / "1.png", make_texture(240, 320, seed=7))
    blank = write_image(tmp_path / "blank" / "1.png", np.full((240, 320, 3), 128, np.uint8))
    pairs = [
        HomographyPair("seq/1-2", "view", textured, textured, np.eye(3)),
        HomographyPair("seq/1-3", "view", textured, textured, np.eye(3)),
        HomographyPair("blank/1-2", "view", blank, textured, np.eye(3)),
        HomographyPair("other/1-2", "illum", textured, textured, np.eye(3)),
    ]
    sift = CountingSIFT()
    vcnn = load_descriptor("vcnn", "cpu", random_weights_dir)
    report = evaluate_pck(pairs, DoGDetector(max_keypoints=300), [sift, vcnn])
    assert sift.calls == 2  # each of the two distinct images is described once
    summary = report.summary()
    for name in ("sift", "vcnn"):
        view = summary[name]["view"]
        assert view["pck@5"] == view["pck@1"] == 1.0
        assert (view["pairs"], view["scored"], view["unscored"]) == (3, 2, ["blank/1-2"])
        assert summary[name]["all"]["scored"] == 3 and summary[name]["illum"]["pck@5"] == 1.0
    blank_record = next(r for r in report.records if r.pair == "blank/1-2")
    assert blank_record.score.num_keypoints[0] == 0
    data = json.loads(report.to_json())
    assert next(p for p in data["pairs"] if p["pair"] == "blank/1-2")["pck"] is None
    table = report.to_markdown()
    assert "| view | 2 of 3 | 100.0 / 100.0 / 100.0 | 100.0 / 100.0 / 100.0 |" in table
    assert "1 pair(s) without keypoints inside the other image, not scored: blank/1-2" in table


def test_split_without_scored_pairs_reports_none(tmp_path: Path) -> None:
    blank = write_image(tmp_path / "b.png", np.full((120, 160, 3), 90, np.uint8))
    pairs = [HomographyPair("b/1-2", "es", blank, blank, np.eye(3))]
    report = evaluate_pck(pairs, DoGDetector(), [load_descriptor("sift")])
    report.unavailable["gift"] = "no weights"
    assert report.summary()["sift"]["es"]["pck@5"] is None
    json.loads(report.to_json())  # valid JSON: null, not NaN
    table = report.to_markdown()
    assert "| split | pairs | gift | sift |" in table  # the paper's column order
    assert "| es | 0 of 1 | not run | n/a / n/a / n/a |" in table
    assert "- gift: not run: no weights" in table


def test_non_finite_descriptors_are_an_error(tmp_path: Path) -> None:
    class Broken:
        name = "broken"

        def describe(self, image: np.ndarray, kps: Keypoints) -> np.ndarray:
            return np.full((len(kps), 4), np.nan, np.float32)

    image = write_image(tmp_path / "t.png", make_texture(120, 160, seed=1))
    pairs = [HomographyPair("t/1-2", "view", image, image, np.eye(3))]
    with pytest.raises(ValueError, match="'broken' returned non-finite values"):
        evaluate_pck(pairs, DoGDetector(), [Broken()])
