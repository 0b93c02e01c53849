"""Retrieval pairs (``gift pairs --retrieval K``): VLAD over a codebook learned from the
collection finds each image's true neighbours on a synthetic collection."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from giftcli.cli import cli
from giftcli.io.features_file import H5FeatureSink
from giftcli.matching.pairs import make_pairs, read_pairs
from giftcli.matching.retrieval import kmeans, nearest_neighbours, pairs_retrieval, vlad
from giftcli.types import Features

PLACES, VIEWS = 6, 4


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    """A features file of PLACES x VIEWS images: each view of a place has 150 of the
    place's 300 local descriptors (with noise) and 100 descriptors seen nowhere else;
    the places share one pool of 'common' descriptors too, as walls and sky do.
    Names are shuffled, so that neither the order nor the names give the places away."""
    rng = np.random.default_rng(0)
    common = unit(rng.normal(size=(200, 128)))
    prototypes = [unit(rng.normal(size=(300, 128))) for _ in range(PLACES)]
    order = rng.permutation(PLACES * VIEWS)
    path = tmp_path_factory.mktemp("retrieval") / "features.h5"
    sink = H5FeatureSink(path, {"descriptor": "synthetic"})
    place_of = {}
    for index, image in enumerate(order):
        place = int(image) // VIEWS
        seen = prototypes[place][rng.choice(300, 150, replace=False)]
        parts = [seen, common[rng.choice(200, 60)], unit(rng.normal(size=(100, 128)))]
        descriptors = unit(np.concatenate(parts) + 0.03 * rng.normal(size=(310, 128)))
        name = f"img{index:02d}.jpg"
        place_of[name] = place
        n = len(descriptors)
        sink.put(name, Features(rng.uniform(0, 99, (n, 2)), descriptors, np.ones(n), (100, 100)))
    sink.close()
    return path, place_of


def test_retrieval_finds_the_other_views_of_each_place(places):
    path, place_of = places
    pairs = pairs_retrieval(path, VIEWS - 1)
    assert len(pairs) == PLACES * VIEWS * (VIEWS - 1)  # each image's K, before dedup
    wrong = [(a, b) for a, b in pairs if place_of[a] != place_of[b]]
    assert wrong == []


def test_pairs_file_of_retrieval_and_sequential_pairs(places, tmp_path):
    path, place_of = places
    out = tmp_path / "pairs.txt"
    made = make_pairs(path, out, sequential=1, retrieval=VIEWS - 1)
    names = sorted(place_of)
    sequential = list(zip(names, names[1:], strict=False))
    assert made[: len(sequential)] == sequential  # the sequential pairs first
    assert read_pairs(out) == made
    retrieved = {frozenset(p) for p in made[len(sequential) :]}
    true = {frozenset((a, b)) for a in names for b in names if a < b and place_of[a] == place_of[b]}
    assert retrieved == true - {frozenset(p) for p in sequential}
    result = CliRunner().invoke(cli, ["pairs", str(path), "-o", str(out), "--retrieval", "3"])
    assert result.exit_code == 0, result.output
    assert {frozenset(p) for p in read_pairs(out)} == true


def test_retrieval_needs_a_features_file(tmp_path):
    (tmp_path / "list.txt").write_text("a.jpg\nb.jpg\n")
    args = ["pairs", str(tmp_path / "list.txt"), "-o", str(tmp_path / "p.txt"), "--retrieval", "2"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 1
    assert "list.txt: retrieval needs a features file" in result.output
    result = CliRunner().invoke(cli, [*args, "--exhaustive"])
    assert result.exit_code == 2
    assert not (tmp_path / "p.txt").exists()


def test_kmeans_vlad_and_exact_search():
    rng = np.random.default_rng(1)
    centres = unit(rng.normal(size=(5, 16))) * 3
    points = np.concatenate([c + 0.05 * rng.normal(size=(40, 16)) for c in centres])
    found = kmeans(points, 5)
    distances = np.linalg.norm(found[:, None] - centres[None], axis=2)
    assert sorted(distances.argmin(1)) == [0, 1, 2, 3, 4] and distances.min(1).max() < 0.1
    vector = vlad(points[:50].astype(np.float32), found)
    assert vector.shape == (80,) and np.isclose(np.linalg.norm(vector), 1.0)
    assert not vlad(np.zeros((0, 16), np.float32), found).any()
    vectors = unit(rng.normal(size=(7, 8)))
    neighbours = nearest_neighbours(vectors, 3)
    similarity = vectors @ vectors.T
    np.fill_diagonal(similarity, -np.inf)
    np.testing.assert_array_equal(neighbours, np.argsort(-similarity, axis=1)[:, :3])
    assert nearest_neighbours(vectors, 50).shape == (7, 6)
