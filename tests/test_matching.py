"""Mutual-NN matching (against a brute-force reference, bounded memory) and ``match_pairs``
into hloc matches files (layout, resume, crash, bad input)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from giftcli.io.features_file import FeaturesError, H5FeatureSource, features_datasets
from giftcli.io.match_input import validate_match_input
from giftcli.io.matches_file import H5MatchSink, MatchInputError, read_match_pairs, read_matches
from giftcli.io.staged_h5 import OutputMismatchError, StagedH5Writer
from giftcli.matching.match_pairs import match_pairs, match_provenance
from giftcli.matching.mutual_nn import MatchConfig, mutual_nn_match
from giftcli.types import Features


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def reference_match(d0, d1, ratio=None, max_distance=None):
    """Brute force on the full distance matrix."""
    dist = np.sqrt(np.maximum(((d0[:, None, :] - d1[None]) ** 2).sum(-1), 0))
    nn01, nn10 = dist.argmin(1), dist.argmin(0)
    m = np.full(len(d0), -1)
    for i, j in enumerate(nn01):
        ok = nn10[j] == i
        if ratio is not None and d1.shape[0] > 1:
            ok &= dist[i, j] <= ratio * np.sort(dist[i])[1]
        if max_distance is not None:
            ok &= dist[i, j] <= max_distance
        if ok:
            m[i] = j
    return m


def test_planted_permutation_is_recovered():
    rng = np.random.default_rng(0)
    d0 = unit(rng.normal(size=(300, 64)))
    perm = rng.permutation(300)
    d1 = unit(d0[perm] + 0.01 * rng.normal(size=(300, 64)))
    matches0, scores0 = mutual_nn_match(d0, d1)
    assert matches0.dtype == np.int64 and scores0.dtype == np.float32
    np.testing.assert_array_equal(matches0, np.argsort(perm))
    assert scores0.min() > 0.99  # (1 + cos) / 2 of nearly identical unit vectors


@pytest.mark.parametrize("block_elements", [7, 1000, 1 << 22])
def test_same_as_brute_force_whatever_the_block_size(block_elements):
    rng = np.random.default_rng(1)
    d0, d1 = unit(rng.normal(size=(157, 16))), unit(rng.normal(size=(203, 16)))
    expected = reference_match(d0, d1)
    got, scores = mutual_nn_match(d0, d1, block_elements=block_elements)
    np.testing.assert_array_equal(got, expected)
    assert (got >= 0).sum() > 20  # random 16-d vectors still have mutual neighbours
    i = np.flatnonzero(got >= 0)
    np.testing.assert_allclose(scores[i], (1 + (d0[i] * d1[got[i]]).sum(1)) / 2, atol=1e-5)
    assert np.all(scores[got < 0] == 0)


def test_ratio_test_drops_ambiguous_matches():
    rng = np.random.default_rng(2)
    d1 = unit(rng.normal(size=(50, 32)))
    twin = unit(d1[0:1] + 0.05 * rng.normal(size=(1, 32)))
    d1 = np.vstack([d1, twin])  # image 1 has two near-identical descriptors
    between = (d1[0] + d1[50]) / 2  # as close to one twin as to the other
    d0 = unit(np.vstack([between, d1[10] + 0.01 * rng.normal(size=32)]))
    plain, _ = mutual_nn_match(d0, d1)
    assert plain[0] in (0, 50) and plain[1] == 10
    ratio, _ = mutual_nn_match(d0, d1, MatchConfig(ratio=0.8))
    assert ratio[0] == -1 and ratio[1] == 10
    np.testing.assert_array_equal(ratio, reference_match(d0, d1, ratio=0.8))


def test_max_distance_drops_far_matches():
    rng = np.random.default_rng(3)
    d0, d1 = unit(rng.normal(size=(120, 8))), unit(rng.normal(size=(90, 8)))
    plain, _ = mutual_nn_match(d0, d1)
    capped, _ = mutual_nn_match(d0, d1, MatchConfig(max_distance=0.5))
    i = np.flatnonzero(plain >= 0)
    dist = np.linalg.norm(d0[i] - d1[plain[i]], axis=1)
    assert 0 < (dist <= 0.5).sum() < len(i)  # the cap is neither vacuous nor total
    np.testing.assert_array_equal(capped[i], np.where(dist <= 0.5, plain[i], -1))
    np.testing.assert_array_equal(capped, reference_match(d0, d1, max_distance=0.5))


def test_empty_inputs_and_bad_shapes():
    d = unit(np.random.default_rng(4).normal(size=(5, 8)))
    m, s = mutual_nn_match(np.zeros((0, 8)), d)
    assert m.shape == (0,) and s.shape == (0,) and m.dtype == np.int64
    m, s = mutual_nn_match(d, np.zeros((0, 8)))
    assert m.tolist() == [-1] * 5 and s.tolist() == [0] * 5
    m, _ = mutual_nn_match(d[:1], d[3:4])
    assert m.tolist() == [0]  # one against one: mutual by definition, no ratio without a 2nd
    with pytest.raises(ValueError, match="dimensions differ: 8 vs 4"):
        mutual_nn_match(d, d[:, :4])
    with pytest.raises(ValueError, match="ratio"):
        MatchConfig(ratio=1.5)


def test_memory_stays_bounded_at_10k_keypoints():
    """10k x 10k: a full float32 distance matrix alone would be 400 MB."""
    script = textwrap.dedent(
        """
        import resource, numpy as np, torch
        from giftcli.matching.mutual_nn import mutual_nn_match
        torch.set_num_threads(2)
        rng = np.random.default_rng(0)
        n = 10_000
        d0 = rng.normal(size=(n, 128)).astype(np.float32)
        d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
        perm = rng.permutation(n)
        d1 = d0[perm] + 0.01 * rng.normal(size=(n, 128)).astype(np.float32)
        mutual_nn_match(d0[:10], d1[:10])  # warm up torch's allocator
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        m, _ = mutual_nn_match(d0, d1)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        assert (m == np.argsort(perm)).all(), "wrong matches"
        print((after - before) / 1024)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    peak_growth_mb = float(out.stdout.strip().splitlines()[-1])
    assert peak_growth_mb < 150, f"peak memory grew by {peak_growth_mb:.0f} MB"


# --- match_pairs into hloc matches files -------------------------------------------------


def write_features(path, descs: dict[str, np.ndarray], descriptor="sift"):
    dims = {d.shape[1] for d in descs.values()}
    writer = StagedH5Writer(path, {"descriptor": descriptor, "descriptor_dim": min(dims)})
    rng = np.random.default_rng(5)
    for name, d in descs.items():
        kp = rng.uniform(0, 100, (len(d), 2))
        writer.put(name, features_datasets(Features(kp, d, np.ones(len(d)), (100, 100))))
    writer.close()


@pytest.fixture
def features(tmp_path):
    rng = np.random.default_rng(6)
    base = unit(rng.normal(size=(60, 32)))
    descs = {
        "a.png": base[:50],
        "sub/b.png": unit(base[10:60] + 0.01 * rng.normal(size=(50, 32))),
        "c.png": unit(rng.normal(size=(40, 32))),
        "empty.png": np.zeros((0, 32), np.float32),
    }
    path = tmp_path / "features.h5"
    write_features(path, descs)
    return path, descs


def run(features_path, pairs, output, overwrite=False, config=None):
    config = config or MatchConfig()
    source = H5FeatureSource(features_path)
    sink = H5MatchSink(output, match_provenance(source.attrs, config), overwrite=overwrite)
    return match_pairs(source, pairs, [sink], config)


def test_matches_file_has_the_hloc_layout(features, tmp_path):
    path, descs = features
    out = tmp_path / "matches.h5"
    pairs = [("a.png", "sub/b.png"), ("sub/b.png", "a.png"), ("a.png", "empty.png")]
    report = run(path, pairs, out)
    assert report.done == 2  # the reversed duplicate is the same unordered pair
    with h5py.File(out, "r") as f:
        entry = f["a.png/sub-b.png"]
        assert entry["matches0"].dtype == np.int32 and entry["matches0"].shape == (50,)
        assert entry["matching_scores0"].dtype == np.float32
        assert "sub-b.png" not in f or "a.png" not in f["sub-b.png"]
        assert f["a.png/empty.png/matches0"][()].tolist() == [-1] * 50
        assert f.attrs["matcher"] == "mutual-nn" and f.attrs["descriptor"] == "sift"
    idx, scores = read_matches(out, "a.png", "sub/b.png")
    # a[10:50] are b[0:40] up to noise: all of them found, no wrong ones.
    assert {(int(i), int(j)) for i, j in idx} >= {(i, i - 10) for i in range(10, 50)}
    assert all(j == i - 10 for i, j in idx if i >= 10)
    assert len(scores) == len(idx)
    assert read_match_pairs(out, list(descs)) == [("a.png", "empty.png"), ("a.png", "sub/b.png")]


def test_rerun_resumes_and_a_crash_loses_nothing(features, tmp_path):
    path, _ = features
    out = tmp_path / "matches.h5"
    run(path, [("a.png", "sub/b.png")], out)
    # A run that dies after staging one pair (no close, no commit)...
    source = H5FeatureSource(path)
    sink = H5MatchSink(out, match_provenance(source.attrs, MatchConfig()))
    m, s = mutual_nn_match(source.read("a.png").descriptors, source.read("c.png").descriptors)
    sink.put("a.png", "c.png", m, s)
    del sink
    # ...is resumed: both earlier pairs are skipped, the new one is matched.
    pairs = [("a.png", "sub/b.png"), ("a.png", "c.png"), ("sub/b.png", "c.png")]
    report = run(path, pairs, out)
    assert (report.done, report.skipped) == (1, 2)
    with h5py.File(out, "r") as f:
        assert {"a.png/sub-b.png", "a.png/c.png", "sub-b.png/c.png"} <= {
            f"{k}/{k2}" for k in f for k2 in f[k]
        }
    assert not (tmp_path / "matches.h5.staging").exists()


def test_other_settings_do_not_mix_into_an_existing_output(features, tmp_path):
    path, descs = features
    out = tmp_path / "matches.h5"
    run(path, [("a.png", "c.png")], out)
    before = out.read_bytes()
    with pytest.raises(OutputMismatchError, match="matcher_config"):
        run(path, [("a.png", "sub/b.png")], out, config=MatchConfig(ratio=0.8))
    other = tmp_path / "vcnn.h5"
    write_features(other, descs, descriptor="vcnn")
    with pytest.raises(OutputMismatchError, match="descriptor='sift'"):
        run(other, [("a.png", "sub/b.png")], out)
    assert out.read_bytes() == before
    run(other, [("a.png", "sub/b.png")], out, overwrite=True)
    assert read_match_pairs(out, list(descs)) == [("a.png", "sub/b.png")]


def test_validation_lists_every_problem(features, tmp_path):
    path, descs = features
    source = H5FeatureSource(path)
    with pytest.raises(MatchInputError, match=r"2 image\(s\) not in .*features.h5: x.png, y.png"):
        validate_match_input(source, [("a.png", "x.png"), ("y.png", "c.png")], "pairs.txt")
    with pytest.raises(MatchInputError, match="holds 'sift' descriptors, expected 'gift'"):
        validate_match_input(source, [("a.png", "c.png")], "pairs.txt", "gift")
    mixed = tmp_path / "mixed.h5"
    write_features(mixed, {"a.png": descs["a.png"], "short.png": descs["c.png"][:, :16]})
    with pytest.raises(MatchInputError, match=r"dimension 16 expected.*a.png \(32\)"):
        validate_match_input(H5FeatureSource(mixed), [("a.png", "short.png")], "pairs.txt")
    clash = tmp_path / "clash.h5"
    write_features(clash, {"a/b.png": descs["a.png"], "a-b.png": descs["c.png"]})
    with pytest.raises(MatchInputError, match="same hloc pair key"):
        validate_match_input(H5FeatureSource(clash), [("a/b.png", "a-b.png")], "pairs.txt")
    text = tmp_path / "features.txt"
    text.write_text("a.png b.png\n")
    with pytest.raises(FeaturesError, match="features.txt: not an HDF5"):
        H5FeatureSource(text)
