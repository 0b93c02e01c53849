"""hloc-layout HDF5: exact layout, nested names, empty arrays, staged resume, provenance."""

from __future__ import annotations

import itertools

import h5py
import numpy as np
import pytest
from conftest import h5_contents

from giftcli.io import staged_h5
from giftcli.io.features_file import features_datasets, read_features
from giftcli.io.h5_reading import list_h5_names, read_attrs
from giftcli.io.matches_file import names_to_pair, read_matches
from giftcli.io.staged_h5 import OutputMismatchError, StagedH5Writer
from giftcli.types import Features

ATTRS = {"gift_version": "0.1.0", "descriptor": "gift", "weights_sha256": "abc", "resize_max": 640}


def fake_features(n: int, dim: int = 128, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)  # as gift writes them
    return features_datasets(
        Features(rng.uniform(0, 100, (n, 2)), desc, rng.uniform(size=n), (640, 480))
    )


def write(path, items: dict[str, dict], attrs=ATTRS, **kwargs) -> None:
    writer = StagedH5Writer(path, attrs, **kwargs)
    for name, datasets in items.items():
        writer.put(name, datasets)
    writer.close()


def test_layout_and_round_trip(tmp_path):
    path = tmp_path / "feats.h5"
    items = {"db/seq 1/img0.jpg": fake_features(5), "q.png": fake_features(3, seed=1)}
    write(path, items)
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == ["db", "q.png"]  # a "/" in a name nests groups
        g = f["db/seq 1/img0.jpg"]
        assert sorted(g.keys()) == ["descriptors", "image_size", "keypoints", "scores"]
        assert (g["keypoints"].shape, g["keypoints"].dtype) == ((5, 2), np.float32)
        assert (g["descriptors"].shape, g["descriptors"].dtype) == ((128, 5), np.float32)
        assert (g["scores"].shape, g["scores"].dtype) == ((5,), np.float32)
        assert (g["image_size"].shape, g["image_size"].dtype) == ((2,), np.int64)
        np.testing.assert_array_equal(g["image_size"][()], [640, 480])
    assert list_h5_names(path) == ["db/seq 1/img0.jpg", "q.png"]
    assert read_attrs(path) == ATTRS
    for name, datasets in items.items():
        feats = read_features(path, name)
        np.testing.assert_array_equal(feats.keypoints, datasets["keypoints"])
        np.testing.assert_array_equal(feats.descriptors, datasets["descriptors"].T)  # (N, D)
        np.testing.assert_array_equal(feats.scores, datasets["scores"])
        np.testing.assert_array_equal(feats.image_size, [640, 480])
    assert not (tmp_path / "feats.h5.staging").exists()
    with pytest.raises(KeyError, match="no features for image 'nope.jpg'"):
        read_features(path, "nope.jpg")


def test_empty_arrays(tmp_path):
    path = tmp_path / "feats.h5"
    write(path, {"blank.png": fake_features(0)})
    assert list_h5_names(path) == ["blank.png"]
    feats = read_features(path, "blank.png")
    assert feats.keypoints.shape == (0, 2) and feats.descriptors.shape == (0, 128)
    assert feats.scores.shape == (0,)
    with h5py.File(path, "r") as f:
        assert f["blank.png/descriptors"].shape == (128, 0)


def test_staged_work_survives_a_crash(tmp_path):
    path = tmp_path / "feats.h5"
    writer = StagedH5Writer(path, ATTRS)
    writer.put("a.jpg", fake_features(2))
    writer.put("b/c.jpg", fake_features(3))
    del writer  # killed before any commit: nothing at the output path
    assert not path.exists()
    resumed = StagedH5Writer(path, ATTRS)
    assert resumed.done_names() == {"a.jpg", "b/c.jpg"}
    resumed.put("d.jpg", fake_features(1))
    resumed.close()
    assert list_h5_names(path) == ["a.jpg", "b/c.jpg", "d.jpg"]
    assert read_features(path, "b/c.jpg").keypoints.shape == (3, 2)


def test_a_finished_file_is_staged_whole_and_committed_as_its_items(tmp_path):
    items = {f"seq/{i}.jpg": fake_features(i + 1, seed=i) for i in range(4)}
    items["blank.png"] = fake_features(0)
    shard, one = tmp_path / "shard.h5", tmp_path / "one.h5"
    write(shard, items)
    write(one, {"x.jpg": fake_features(2, seed=9), **items})
    path = tmp_path / "out.h5"
    writer = StagedH5Writer(path, ATTRS)
    writer.put("x.jpg", fake_features(2, seed=9))
    writer.put_file(shard, list(items))
    (staged,) = (tmp_path / "out.h5.staging").glob("*.h5")
    assert staged.stat().st_ino == shard.stat().st_ino  # linked, not copied
    del writer  # killed before a commit
    shard.unlink()  # (the cluster's driver removes a merged shard's file)
    resumed = StagedH5Writer(path, ATTRS)
    assert resumed.done_names() == {"x.jpg", *items}
    resumed.close()
    assert h5_contents(path) == h5_contents(one)
    assert not (tmp_path / "out.h5.staging").exists()


def test_a_staged_file_joins_groups_the_output_has_and_replaces_its_items(tmp_path):
    items = {n: fake_features(2, seed=i) for i, n in enumerate(["s/0.jpg", "s/1.jpg", "t/2.jpg"])}
    write(tmp_path / "shard.h5", items)
    write(tmp_path / "one.h5", {"s/9.jpg": fake_features(1), **items})
    path = tmp_path / "out.h5"
    write(path, {"s/9.jpg": fake_features(1), "s/0.jpg": fake_features(3, seed=7)})
    writer = StagedH5Writer(path, ATTRS)
    writer.put_file(tmp_path / "shard.h5", list(items))
    writer.close()
    assert h5_contents(path) == h5_contents(tmp_path / "one.h5")  # s/0.jpg replaced


def test_torn_staging_write_is_ignored(tmp_path, monkeypatch):
    """A kill while an item is being staged leaves a partial file that resume must skip."""
    path = tmp_path / "feats.h5"
    writer = StagedH5Writer(path, ATTRS)
    writer.put("a.jpg", fake_features(2))

    def killed_savez(file, **arrays):
        file.write(b"PK\x03\x04 half a zip")
        raise OSError("killed")

    monkeypatch.setattr(staged_h5.np, "savez", killed_savez)
    with pytest.raises(OSError, match="killed"):
        writer.put("b.jpg", fake_features(3))
    monkeypatch.undo()
    del writer  # the process died: its lock is gone
    resumed = StagedH5Writer(path, ATTRS)
    assert resumed.done_names() == {"a.jpg"}
    resumed.close()
    assert list_h5_names(path) == ["a.jpg"]


def test_periodic_commits_and_resume(tmp_path):
    path = tmp_path / "feats.h5"
    writer = StagedH5Writer(path, ATTRS, commit_every=2)
    for i in range(3):
        writer.put(f"{i}.jpg", fake_features(2, seed=i))
    assert list_h5_names(path) == ["0.jpg", "1.jpg"]  # committed; 2.jpg only staged
    del writer  # killed
    assert StagedH5Writer(path, ATTRS).done_names() == {"0.jpg", "1.jpg", "2.jpg"}


def test_commits_grow_with_the_output_so_copying_stays_linear(tmp_path, monkeypatch):
    path = tmp_path / "feats.h5"
    writer = StagedH5Writer(path, ATTRS, commit_every=2)
    sizes = []
    commit = writer.commit

    def counted() -> None:
        commit()
        sizes.append(len(list_h5_names(path)))

    monkeypatch.setattr(writer, "commit", counted)
    for i in range(200):
        writer.put(f"{i}.jpg", fake_features(1, seed=i))
    # each commit adds at least half of what was there: about log_1.5(100) commits, not 100
    assert 8 <= len(sizes) <= 14
    assert all(b - a >= max(2, a // 2) for a, b in itertools.pairwise(sizes))
    writer.close()
    assert len(list_h5_names(path)) == 200
    resumed = StagedH5Writer(path, ATTRS, commit_every=2)  # a rerun counts what is there
    for i in range(200, 260):
        resumed.put(f"{i}.jpg", fake_features(1, seed=i))
    assert len(list_h5_names(path)) == 200  # 60 staged < 200 // 2: not yet committed
    resumed.close()
    assert len(list_h5_names(path)) == 260


def test_failed_commit_keeps_the_old_output(tmp_path, monkeypatch):
    """A crash inside a commit (here: the final rename fails) loses nothing."""
    path = tmp_path / "feats.h5"
    write(path, {"old.jpg": fake_features(2)})
    writer = StagedH5Writer(path, ATTRS)
    writer.put("new.jpg", fake_features(4))

    def crash(src, dst):
        raise OSError("killed")

    monkeypatch.setattr(staged_h5.os, "replace", crash)
    with pytest.raises(OSError, match="killed"):
        writer.commit()
    monkeypatch.undo()
    assert list_h5_names(path) == ["old.jpg"]
    assert list(tmp_path.glob("feats.h5.tmp-*"))  # the half-made copy ...
    del writer  # killed
    resumed = StagedH5Writer(path, ATTRS)
    assert not list(tmp_path.glob("feats.h5.tmp-*"))  # ... is cleaned up
    assert resumed.done_names() == {"old.jpg", "new.jpg"}
    resumed.close()
    assert list_h5_names(path) == ["new.jpg", "old.jpg"]


def test_provenance_mismatch(tmp_path):
    path = tmp_path / "feats.h5"
    write(path, {"a.jpg": fake_features(2)})
    with pytest.raises(OutputMismatchError, match=r"feats.h5 was made with descriptor='gift'"):
        StagedH5Writer(path, {**ATTRS, "descriptor": "sift"})
    with pytest.raises(OutputMismatchError, match="weights_sha256"):
        StagedH5Writer(path, {**ATTRS, "weights_sha256": "def"})
    # Another gift version is fine: the features are the same.
    assert StagedH5Writer(path, {**ATTRS, "gift_version": "9.9"}).done_names() == {"a.jpg"}


def test_provenance_mismatch_with_staged_work(tmp_path):
    path = tmp_path / "feats.h5"
    StagedH5Writer(path, ATTRS).put("a.jpg", fake_features(2))
    with pytest.raises(OutputMismatchError, match="staged work in"):
        StagedH5Writer(path, {**ATTRS, "resize_max": 0})


def test_overwrite_starts_afresh(tmp_path):
    path = tmp_path / "feats.h5"
    write(path, {"a.jpg": fake_features(2), "b.jpg": fake_features(2)})
    other = {**ATTRS, "descriptor": "sift"}
    writer = StagedH5Writer(path, other, overwrite=True)
    assert writer.done_names() == set()
    assert list_h5_names(path) == ["a.jpg", "b.jpg"]  # untouched until the first commit
    writer.put("a.jpg", fake_features(7))
    writer.close()
    assert list_h5_names(path) == ["a.jpg"]
    assert read_attrs(path)["descriptor"] == "sift"
    assert read_features(path, "a.jpg").keypoints.shape == (7, 2)


def test_an_unfinished_overwrite_never_replaces_the_output(tmp_path):
    path = tmp_path / "feats.h5"
    write(path, {"a.jpg": fake_features(2), "b.jpg": fake_features(2)})
    before = path.read_bytes()
    writer = StagedH5Writer(path, ATTRS, overwrite=True, commit_every=1)
    writer.put("a.jpg", fake_features(5))  # a commit is due, but would drop b.jpg
    assert path.read_bytes() == before
    writer.abort()
    assert path.read_bytes() == before
    resumed = StagedH5Writer(path, ATTRS)  # without overwrite: finishes it
    assert resumed.done_names() == {"a.jpg"}
    resumed.put("c.jpg", fake_features(1))
    resumed.close()
    assert list_h5_names(path) == ["a.jpg", "c.jpg"]
    StagedH5Writer(path, ATTRS, overwrite=True).close()  # an overwrite that made nothing
    assert list_h5_names(path) == ["a.jpg", "c.jpg"]


def test_abort_commits_what_only_adds(tmp_path):
    path = tmp_path / "feats.h5"
    writer = StagedH5Writer(path, ATTRS)
    writer.abort()  # nothing done: nothing written, nothing left
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    write(path, {"a.jpg": fake_features(2)})
    writer = StagedH5Writer(path, ATTRS)
    writer.put("b.jpg", fake_features(3))
    writer.abort()
    assert list_h5_names(path) == ["a.jpg", "b.jpg"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["feats.h5"]


def test_read_matches_either_order(tmp_path):
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group(names_to_pair("db/a.jpg", "q/b.jpg"))
        g.create_dataset("matches0", data=np.array([2, -1, 0], np.int32))
        g.create_dataset("matching_scores0", data=np.array([0.9, 0.0, 0.5], np.float32))
    assert names_to_pair("db/a.jpg", "q/b.jpg") == "db-a.jpg/q-b.jpg"
    pairs, scores = read_matches(path, "db/a.jpg", "q/b.jpg")
    np.testing.assert_array_equal(pairs, [[0, 2], [2, 0]])
    np.testing.assert_allclose(scores, [0.9, 0.5])
    flipped, _ = read_matches(path, "q/b.jpg", "db/a.jpg")
    np.testing.assert_array_equal(flipped, [[2, 0], [0, 2]])
    with pytest.raises(KeyError, match="no matches"):
        read_matches(path, "db/a.jpg", "other.jpg")
