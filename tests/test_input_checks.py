"""Every file gift reads is checked where it is read: features files, matches files,
pairs files, COLMAP databases and Strecha camera files, bad ones refused by one
``Error: FILE...`` line with the outputs unchanged. Table-driven cases per format, then a
seeded fuzz run over generated bad files."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import make_texture, write_image

from giftcli.cli import cli
from giftcli.evaluation.ground_truth import (
    GroundTruthError,
    pinhole,
    read_colmap_model,
    read_strecha_camera,
    write_colmap_model,
)
from giftcli.io.features_file import read_features
from giftcli.io.matches_file import read_matches

SIFT = ["--descriptor", "sift", "--max-keypoints", "60", "-q"]


def gift(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], prog_name="gift")


def refused(result, *expected: str) -> str:
    """The one ``Error:`` line of a refusal (exit 1, no traceback), holding ``expected``."""
    assert result.exit_code == 1, result.output + repr(result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    errors = [ln for ln in result.stderr.splitlines() if ln.startswith("Error: ")]
    assert len(errors) == 1, result.stderr
    for text in expected:
        assert text in result.stderr, result.stderr
    return errors[0]


def digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    """Four textured images, their SIFT features, all pairs' matches and a pairs file."""
    root = tmp_path_factory.mktemp("made")
    for i in range(4):
        write_image(root / "images" / f"{i:02d}.png", make_texture(96, 128, seed=i))
    assert gift("extract", root / "images", "-o", root / "f.h5", *SIFT).exit_code == 0
    assert gift("match", root / "f.h5", "-o", root / "m.h5", "-q").exit_code == 0
    (root / "pairs.txt").write_text("00.png 01.png\n01.png 02.png\n02.png 03.png\n")
    return root


def copy(made: Path, tmp_path: Path, *names: str) -> list[Path]:
    out = []
    for name in names:
        shutil.copy(made / name, tmp_path / name)
        out.append(tmp_path / name)
    return out


def edit_features(path: Path, change) -> None:
    with h5py.File(path, "a") as f:
        change(f, f["00.png"])


def replace(group: h5py.Group, key: str, value) -> None:
    del group[key]
    group[key] = value


def _nan(f, g):
    d = g["descriptors"][()]
    d[3, 5] = np.nan
    replace(g, "descriptors", d)


def _inf_keypoint(f, g):
    k = g["keypoints"][()]
    k[0, 0] = np.inf
    replace(g, "keypoints", k)


def _all_nan(f, g):
    replace(g, "descriptors", np.full(g["descriptors"].shape, np.nan, np.float32))


def _scaled(f, g):
    replace(g, "descriptors", g["descriptors"][()] * 3)


def _outside(f, g):
    k = g["keypoints"][()]
    k[1] = (5000, 10)
    replace(g, "keypoints", k)


def _few_scores(f, g):
    replace(g, "scores", g["scores"][()][:-1])


FEATURE_CASES = {
    "NaN descriptor": (_nan, "NaN or infinite"),
    "infinite keypoint": (_inf_keypoint, "NaN or infinite"),
    "image of NaNs": (_all_nan, "NaN or infinite"),
    "descriptors not unit length": (_scaled, "not unit length"),
    "keypoint outside the image": (_outside, "outside the 128x96 image"),
    "no image_size": (lambda f, g: g.__delitem__("image_size"), "no image_size dataset"),
    "1-D descriptors": (
        lambda f, g: replace(g, "descriptors", g["descriptors"][()].ravel()),
        "expected (D, N)",
    ),
    "scores of another length": (_few_scores, "scores have shape"),
    "negative image size": (
        lambda f, g: replace(g, "image_size", np.array([-128, 96])),
        "not positive",
    ),
    "text keypoints": (
        lambda f, g: replace(g, "keypoints", np.array([b"a", b"b"])),
        "keypoints",
    ),
}


@pytest.mark.parametrize("case", FEATURE_CASES)
def test_a_bad_image_is_listed_and_the_other_pairs_are_matched(made, tmp_path, case):
    change, message = FEATURE_CASES[case]
    (features,) = copy(made, tmp_path, "f.h5")
    edit_features(features, change)
    out = tmp_path / "m.h5"
    result = gift("match", features, "-o", out, "-q")
    line = refused(result, f"{features}: image 00.png: ", message)
    assert line == "Error: 1 image(s) with unusable features, their pairs not matched: 00.png"
    with h5py.File(out) as f:  # the three pairs without 00.png are there, the others not
        stored = sorted(f"{a}/{b}" for a in f for b in f[a])
    assert stored == ["01.png/02.png", "01.png/03.png", "02.png/03.png"]
    # import-colmap refuses the file whole, naming the image; nothing is written
    db = tmp_path / "x.db"
    refused(gift("import-colmap", features, made / "m.h5", "--database", db), "image 00.png")
    assert not db.exists()
    with pytest.raises(Exception, match="image 00.png"):
        read_features(features, "00.png")


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: f.create_dataset("junk", data=np.zeros(3)), "a dataset at the root"),
    ],
)
def test_a_features_file_out_of_hloc_layout_is_refused(made, tmp_path, change, message):
    (features,) = copy(made, tmp_path, "f.h5")
    with h5py.File(features, "a") as f:
        change(f)
    refused(gift("match", features, "-o", tmp_path / "m.h5"), f"{features}: {message}")
    assert not (tmp_path / "m.h5").exists()


def test_extract_never_adds_to_a_features_file_that_gift_did_not_write(made, tmp_path):
    """An hloc-style file without gift's attributes: its images are not taken as done
    and the file is not relabelled."""
    (features,) = copy(made, tmp_path, "f.h5")
    with h5py.File(features, "a") as f:
        for key in list(f.attrs):
            del f.attrs[key]
    before = digest(features)
    result = gift("extract", made / "images", "-o", features, *SIFT)
    refused(result, f"{features}: not written by gift (no gift_version attribute)")
    assert digest(features) == before
    assert gift("extract", made / "images", "-o", features, *SIFT, "--overwrite").exit_code == 0
    with h5py.File(features) as f:
        assert f.attrs["descriptor"] == "sift"


def test_match_never_adds_to_a_matches_file_that_gift_did_not_write(made, tmp_path):
    features, matches = copy(made, tmp_path, "f.h5", "m.h5")
    with h5py.File(matches, "a") as f:
        for key in list(f.attrs):
            del f.attrs[key]
    before = digest(matches)
    refused(gift("match", features, "-o", matches), f"{matches}: not written by gift")
    assert digest(matches) == before


def test_matches_of_images_extracted_again_are_matched_again_or_refused(made, tmp_path):
    """Other images under the same names: ``gift match`` into the old matches file
    matches every pair again (their keypoints changed), and the old matches are refused
    by name where they are read."""
    features, matches = copy(made, tmp_path, "f.h5", "m.h5")
    stale = tmp_path / "stale.h5"
    shutil.copy(matches, stale)
    shuffled = tmp_path / "images"
    shuffled.mkdir()
    names = sorted(p.name for p in (made / "images").iterdir())
    for name, other in zip(names, names[1:] + names[:1], strict=True):
        shutil.copy(made / "images" / other, shuffled / name)
    result = gift("extract", shuffled, "-o", features, *SIFT, "--overwrite")
    assert result.exit_code == 0, result.output
    # reading the old matches against the new features: refused by name
    db = tmp_path / "x.db"
    refused(
        gift("import-colmap", features, stale, "--database", db),
        f"{stale}: pair (00.png, 01.png)",
        "extracted again since?",
    )
    assert not db.exists()
    # matching into the old file: every pair again, then consistent
    result = gift("match", features, "-o", matches)
    assert result.exit_code == 0, result.output
    assert "6 pair(s) matched again" in result.stderr
    assert "matched 6 pair(s)" in result.stderr
    result = gift("match", features, "-o", matches)
    assert "matched 0 pair(s)" in result.stderr and "skipped 6" in result.stderr
    assert gift("import-colmap", features, matches, "--database", db, "-q").exit_code == 0


def _shorter(f, g):
    replace(g, "matches0", g["matches0"][()][:-2])
    replace(g, "matching_scores0", g["matching_scores0"][()][:-2])


def _beyond(f, g):
    m = g["matches0"][()]
    m[0] = 10_000
    replace(g, "matches0", m)


def _below(f, g):
    m = g["matches0"][()]
    m[0] = -7
    replace(g, "matches0", m)


def _nan_score(f, g):
    s = g["matching_scores0"][()]
    s[0] = np.nan
    replace(g, "matching_scores0", s)


MATCH_CASES = {
    "matches0 shorter than the keypoints": (_shorter, "matches0 entries for the"),
    "index beyond the keypoints": (_beyond, "index 10000 but 01.png has"),
    "index below -1": (_below, "holds -7"),
    "float matches0": (
        lambda f, g: replace(g, "matches0", g["matches0"][()].astype(np.float32)),
        "expected (N0,) ints",
    ),
    "NaN score": (_nan_score, "matching_scores0 are not"),
    "no matches0": (lambda f, g: g.__delitem__("matches0"), "no matches0"),
}


@pytest.mark.parametrize("case", MATCH_CASES)
@pytest.mark.parametrize("with_digests", [True, False], ids=["gift", "hloc"])
def test_a_bad_matches_entry_is_refused_where_it_is_read(made, tmp_path, case, with_digests):
    change, message = MATCH_CASES[case]
    features, matches = copy(made, tmp_path, "f.h5", "m.h5")
    with h5py.File(matches, "a") as f:
        g = f["00.png"]["01.png"]
        if not with_digests:  # as hloc writes them: nothing to tell stale matches by
            for a in f:
                for b in f[a]:
                    del f[a][b]["keypoints_sha1"]
        change(f, g)
    db = tmp_path / "x.db"
    refused(
        gift("import-colmap", features, matches, "--database", db),
        f"{matches}: pair (00.png, 01.png)",
        message,
    )
    assert not db.exists()
    if case in ("float matches0", "NaN score", "no matches0", "index below -1"):
        with pytest.raises(Exception, match="pair"):
            read_matches(matches, "00.png", "01.png")


def test_a_name_that_is_not_utf8_is_listed_and_the_others_are_done(made, tmp_path):
    folder = tmp_path / "images"
    shutil.copytree(made / "images", folder)
    bad = folder / "bad\udcff.png"  # bytes b"bad\xff.png" on disk
    shutil.copy(folder / "00.png", bad)
    out = tmp_path / "f.h5"
    for _ in range(2):  # a rerun ends the same way
        result = gift("extract", folder, "-o", out, *SIFT)
        line = refused(result, "the name is not valid UTF-8")
        assert line.startswith("Error: 1 image(s) failed: bad")
        with h5py.File(out) as f:
            assert sorted(f) == ["00.png", "01.png", "02.png", "03.png"]


def test_pairs_files_are_checked(made, tmp_path):
    cases = {
        b"00.png\n": "expected 'name0 name1', got 1 field(s)",
        b"00.png 01.png 02.png\n": "got 3 field(s)",
        b"00.png 00.png\n": "only self-pairs",
        b"\xff\xfe 01.png\n": "not UTF-8",
        b"00.png nothere.png\n": "1 image(s) not in",
        b"# nothing\n": "no pairs in the file",
    }
    out = tmp_path / "m.h5"
    for text, message in cases.items():
        pairs = tmp_path / "pairs.txt"
        pairs.write_bytes(text)
        refused(gift("match", made / "f.h5", "--pairs", pairs, "-o", out), str(pairs), message)
        assert not out.exists()


def test_a_colmap_database_with_bad_keypoints_is_refused(made, tmp_path):
    db = tmp_path / "x.db"
    assert gift("extract", made / "images", "--database", db, *SIFT).exit_code == 0
    with sqlite3.connect(db) as con:
        rows, cols, blob = con.execute("SELECT rows, cols, data FROM keypoints").fetchone()
        points = np.frombuffer(blob, np.float32).reshape(rows, cols).copy()
        points[0, 0] = np.nan
        con.execute("UPDATE keypoints SET data = ? WHERE image_id = 1", (points.tobytes(),))
    result = gift("match", "--database", db, "-q")
    refused(result, f"{db}: image 00.png: keypoints hold 1 value(s) that are NaN")


def test_a_strecha_camera_file_with_an_infinite_centre_is_refused(tmp_path):
    K = "100 0 50\n0 100 40\n0 0 1\n"
    camera = tmp_path / "0000.png.camera"
    camera.write_text(K + "0 0 0\n1 0 0\n0 1 0\n0 0 1\ninf 0 0\n100 80\n")
    with pytest.raises(GroundTruthError, match="0000.png.camera"):
        read_strecha_camera(camera)


# --- the fuzz run ---------------------------------------------------------------------


def _mutate_features(rng: np.random.Generator, f: h5py.File) -> None:
    name = rng.choice(sorted(f))
    g = f[name]
    key = str(rng.choice(["keypoints", "descriptors", "scores", "image_size"]))
    value = g[key][()]
    kind = rng.integers(8)
    if kind == 0:
        del g[key]
    elif kind == 1 and value.size:
        value = value.astype(np.float64)
        value.flat[rng.integers(value.size)] = rng.choice([np.nan, np.inf, -np.inf])
        replace(g, key, value)
    elif kind == 2:
        replace(g, key, value.ravel()[: max(0, value.size - int(rng.integers(1, 4)))])
    elif kind == 3:
        replace(
            g, key, np.concatenate([value.ravel(), value.ravel()]).reshape(-1, *value.shape[1:])
        )
    elif kind == 4:
        replace(g, key, (value * rng.uniform(-50, 50)).astype(value.dtype))
    elif kind == 5:
        replace(g, key, np.array([b"x"] * max(1, value.size)))
    elif kind == 6:
        replace(g, key, value[..., None] if value.ndim else value)
    else:
        f.create_dataset(f"junk{rng.integers(99)}", data=rng.normal(size=3))


def _mutate_matches(rng: np.random.Generator, f: h5py.File) -> None:
    a = rng.choice(sorted(f))
    b = rng.choice(sorted(f[a]))
    g = f[a][b]
    key = str(rng.choice(["matches0", "matching_scores0", "keypoints_sha1"]))
    value = g[key][()]
    kind = rng.integers(6)
    if kind == 0:
        del g[key]
    elif kind == 1:
        replace(g, key, value[: max(0, len(value) - int(rng.integers(1, 5)))])
    elif kind == 2 and value.dtype.kind in "iuf" and value.size:
        value = value.copy()
        value[rng.integers(len(value))] = rng.choice([-5, 999, 10**6])
        replace(g, key, value)
    elif kind == 3:
        replace(g, key, value.astype(np.float32) if value.dtype.kind != "S" else value[::-1])
    elif kind == 4 and value.dtype.kind == "f":
        value = value.copy()
        value[0] = np.nan
        replace(g, key, value)
    else:
        replace(g, key, np.array([b"00" * 8, b"11" * 8]))


def _corrupt_bytes(rng: np.random.Generator, path: Path) -> None:
    data = bytearray(path.read_bytes())
    if rng.integers(2):
        del data[int(rng.integers(len(data))) :]
    else:
        for _ in range(int(rng.integers(1, 30))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
    path.write_bytes(bytes(data))


def _outcome(result) -> int:
    """The exit code of a run that may not crash: 0, or 1 with one ``Error:`` line."""
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        repr(result.exception) + result.output
    )
    assert "Traceback" not in result.output
    assert result.exit_code in (0, 1), result.output
    if result.exit_code:
        assert sum(ln.startswith("Error: ") for ln in result.stderr.splitlines()) == 1
    return result.exit_code


def test_fuzz_generated_bad_files_never_crash_or_pass_where_refused(made, tmp_path):
    """Seeded: features and matches files mutated in their datasets or their bytes, pairs
    files and camera files of random text. Every command ends in exit 0 or one Error line;
    a features file that ``gift match`` refuses (or partly refuses) is refused by
    ``import-colmap`` too; a refusing command leaves its existing output as it was."""
    rng = np.random.default_rng(39)
    counts = {"features": 0, "matches": 0, "pairs": 0, "camera": 0}
    refusals = {"features": 0, "matches": 0, "pairs": 0, "camera": 0}
    for trial in range(120):
        work = tmp_path / f"t{trial}"
        work.mkdir()
        features, matches = copy(made, work, "f.h5", "m.h5")
        target = features if trial % 2 == 0 else matches
        if rng.integers(5) == 0:
            _corrupt_bytes(rng, target)
        else:
            with h5py.File(target, "a") as f:
                (_mutate_features if target == features else _mutate_matches)(rng, f)
        counts["features" if target == features else "matches"] += 1
        out = work / "out.h5"
        shutil.copy(made / "m.h5", out)  # an existing output, with digests that fit
        before = digest(out)
        db = work / "x.db"
        imported = _outcome(gift("import-colmap", features, matches, "--database", db, "-q"))
        assert imported == 0 or not db.exists()
        refusals["features" if target == features else "matches"] += imported
        if target == features:
            matched = _outcome(gift("match", features, "-o", out, "-q"))
            if matched:
                assert imported, "import-colmap took a features file that match refused"
                if digest(out) != before:  # what changed: pairs matched again, none lost
                    with h5py.File(out) as f, h5py.File(made / "m.h5") as g:
                        assert sorted(f"{a}/{b}" for a in f for b in f[a]) == sorted(
                            f"{a}/{b}" for a in g for b in g[a]
                        )
    for trial in range(60):
        pairs = tmp_path / f"pairs{trial}.txt"
        names = ["00.png", "01.png", "02.png", "03.png", "x.png", "", "a b"]
        lines = [
            " ".join(str(rng.choice(names)) for _ in range(int(rng.integers(0, 4))))
            for _ in range(int(rng.integers(0, 5)))
        ]
        data = "\n".join(lines).encode()
        if rng.integers(4) == 0:
            data += bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        pairs.write_bytes(data)
        out = tmp_path / f"pm{trial}.h5"
        refusals["pairs"] += _outcome(gift("match", made / "f.h5", "--pairs", pairs, "-o", out))
        counts["pairs"] += 1
    good = [2759, 0, 1520, 0, 2764, 1006, 0, 0, 1, 0, 0, 0, *np.eye(3).ravel(), 1, 2, 3, 3072, 2048]
    for trial in range(80):
        camera = tmp_path / f"c{trial}" / "0000.png.camera"
        camera.parent.mkdir()
        values = [float(v) for v in good]
        for _ in range(int(rng.integers(0, 3))):
            kind, at = rng.integers(4), int(rng.integers(len(values)))
            if kind == 0:
                values[at] = float(rng.choice([np.nan, np.inf, -np.inf, 0, -1]))
            elif kind == 1:
                del values[at]
            elif kind == 2:
                values[at] += float(rng.normal())
            else:
                values[12:15] = [-v for v in values[12:15]]  # a reflection
        camera.write_text(" ".join(f"{v:g}" for v in values) + "\n")
        try:
            read_strecha_camera(camera)
        except GroundTruthError as e:
            assert str(camera) in str(e) and "\n" not in str(e)
            refusals["camera"] += 1
        counts["camera"] += 1
    assert sum(counts.values()) == 260 and min(counts.values()) >= 60
    # the generator makes bad files, and some that are still good (not everything refused)
    assert all(0.3 * counts[k] < refusals[k] < counts[k] for k in counts), (counts, refusals)


def test_a_colmap_model_with_a_pose_that_is_not_finite_is_refused(tmp_path):
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    good, bad = tmp_path / "good", tmp_path / "bad"
    write_colmap_model(good, [pinhole("a.png", K, np.eye(3), np.zeros(3), 100, 80)], text=False)
    assert set(read_colmap_model(good)) == {"a.png"}
    nan = np.array([np.nan, 0, 0])
    write_colmap_model(bad, [pinhole("a.png", K, np.eye(3), nan, 100, 80)], text=False)
    with pytest.raises(GroundTruthError, match=r"bad: image a.png: a pose or camera that is not"):
        read_colmap_model(bad)
