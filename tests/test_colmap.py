"""COLMAP databases: import of features + matches, the extract/match database sinks and
source, descriptor storage, and refusal of bad input without touching what exists."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pycolmap
import pytest
from conftest import database_tables, has_only_colmap3_tables

from giftcli.evaluation.ground_truth import read_colmap_model
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import make_detector
from giftcli.features.extraction import extract_features, provenance
from giftcli.io.colmap.cameras import CameraOptions, read_intrinsics
from giftcli.io.colmap.schema import ColmapError, read_schema, schema_kept
from giftcli.io.colmap.sinks import ColmapFeatureSink, ColmapMatchSink
from giftcli.io.colmap.source import ColmapFeatureSource
from giftcli.io.features_file import read_features
from giftcli.io.images import read_image
from giftcli.io.matches_file import MatchInputError, read_matches
from giftcli.io.staged_h5 import OutputMismatchError
from giftcli.matching.match_pairs import match_pairs
from giftcli.matching.pairs import pairs_exhaustive
from giftcli.sfm.colmap_import import import_colmap

CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
UNDEFINED = pycolmap.TwoViewGeometryConfiguration.UNDEFINED
CALIBRATED_CONFIGS = {
    CALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.PLANAR,
    pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
}


def write_intrinsics_file(path, cameras):
    path.write_text(
        "# known cameras\n"
        + "".join(
            f"{c.name} {c.model} {c.width} {c.height} {' '.join(map(str, c.params))}\n"
            for c in cameras.values()
        )
    )
    return path


@pytest.mark.parametrize("schema", [3, 4])
def test_import_writes_what_colmaps_importer_writes(posed_scene, scene_matches, tmp_path, schema):
    features, matches = scene_matches
    truth = read_colmap_model(posed_scene / "sparse")
    intrinsics = write_intrinsics_file(tmp_path / "intrinsics.txt", truth)
    database = tmp_path / "db.db"
    report = import_colmap(
        features,
        matches,
        database,
        posed_scene / "images",
        cameras=CameraOptions(intrinsics=intrinsics),
        schema=schema,
    )
    assert (report.num_images, report.num_pairs) == (5, 10)
    assert report.num_verified_pairs == 10 and report.num_inlier_matches > 0.8 * report.num_matches
    assert has_only_colmap3_tables(database) == (schema == 3)
    assert read_schema(database).schema == schema
    with pycolmap.Database.open(str(database)) as db:
        images = {im.name: im for im in db.read_all_images()}
        assert sorted(images) == sorted(truth)
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        rigs, frames = db.read_all_rigs(), db.read_all_frames()
        if schema == 4:
            assert len(cameras) == len(rigs) == len(frames) == 5
            assert {r.ref_sensor_id.id for r in rigs} == set(cameras)
            assert sorted(list(f.data_ids)[0].id for f in frames) == sorted(
                im.image_id for im in images.values()
            )
        else:  # COLMAP 3.x has neither; pycolmap's mapper makes trivial ones
            assert len(cameras) == 5 and rigs == frames == []
        for name, image in images.items():
            camera = cameras[image.camera_id]
            assert camera.model_name == "PINHOLE" and camera.has_prior_focal_length
            np.testing.assert_allclose(camera.params, truth[name].params)
            kp = db.read_keypoints(image.image_id)
            np.testing.assert_allclose(kp, read_features(features, name).keypoints + 0.5, atol=1e-4)
        n0, n1 = "view00.png", "view01.png"
        stored = db.read_matches(images[n0].image_id, images[n1].image_id)
        expected, _ = read_matches(matches, n0, n1)
        np.testing.assert_array_equal(stored, expected)
        assert stored.max() < 4_000_000_000  # no -1 wrapped to 4294967295
        pair_ids, geometries = db.read_two_view_geometries()
        assert len(geometries) == 10
        configs = [pycolmap.TwoViewGeometryConfiguration(g.config) for g in geometries]
        # Known focal lengths: CALIBRATED, or PLANAR* where one plane holds most matches.
        assert set(configs) <= CALIBRATED_CONFIGS and CALIBRATED in configs


def test_default_and_single_cameras(scene_matches, tmp_path):
    features, matches = scene_matches
    database = tmp_path / "db.db"
    import_colmap(features, matches, database)
    with pycolmap.Database.open(str(database)) as db:
        cameras = db.read_all_cameras()
        assert len(cameras) == 5
        for camera in cameras:  # COLMAP's default without EXIF: f = 1.2 x longer side
            assert camera.model_name == "SIMPLE_RADIAL" and not camera.has_prior_focal_length
            np.testing.assert_allclose(camera.params, [384.0, 160.0, 120.0, 0.0])
        configs = {g.config for g in db.read_two_view_geometries()[1]}
        assert configs and UNDEFINED not in configs and CALIBRATED not in configs
    import_colmap(
        features,
        matches,
        database,
        cameras=CameraOptions("PINHOLE", single=True),
        overwrite=True,
        schema=4,
    )
    with pycolmap.Database.open(str(database)) as db:
        assert db.num_cameras() == 1 and db.num_rigs() == 1 and db.num_frames() == 5
        assert db.read_all_cameras()[0].model_name == "PINHOLE"
        assert {im.camera_id for im in db.read_all_images()} == {1}


def test_bad_input_is_refused_and_nothing_is_lost(posed_scene, scene_matches, tmp_path):
    features, matches = scene_matches
    database = tmp_path / "db.db"
    import_colmap(features, matches, database)
    before = database.read_bytes()
    with pytest.raises(ColmapError, match="already exists; pass --overwrite"):
        import_colmap(features, matches, database)

    bad = tmp_path / "intrinsics.txt"
    bad.write_text("view00.png PINHOLE 320 240 260 260 160\n")
    with pytest.raises(ColmapError, match=r"intrinsics.txt:1: PINHOLE takes 4 parameters, got 3"):
        import_colmap(
            features, matches, database, cameras=CameraOptions(intrinsics=bad), overwrite=True
        )
    bad.write_text("view00.png PINHOLE 640 480 260 260 160 120\n")
    with pytest.raises(ColmapError, match="is 640x480 there, but 320x240"):
        import_colmap(
            features, matches, database, cameras=CameraOptions(intrinsics=bad), overwrite=True
        )
    bad.write_text("view00.png FISHY 320 240 1 2 3\n")
    with pytest.raises(ColmapError, match="unknown camera model 'FISHY'"):
        read_intrinsics(bad)

    corrupt = tmp_path / "matches.h5"
    shutil.copy(matches, corrupt)
    with h5py.File(corrupt, "a") as f:
        f["view00.png/view01.png/matches0"][0] = 99_999
    with pytest.raises(MatchInputError, match="index 99999 but view01.png has"):
        import_colmap(features, corrupt, database, overwrite=True)
    assert database.read_bytes() == before
    assert not list(tmp_path.glob("db.db.tmp-*"))


def extract_into(sink, image_dir, descriptor):
    detector = make_detector("dog", max_keypoints=300)
    return extract_features(image_dir, sink, detector, descriptor)


def extract_in_schema(database, images, descriptor, schema):
    """``gift extract --database DATABASE --colmap-schema SCHEMA`` (300 DoG keypoints)."""
    attrs = provenance(make_detector("dog", max_keypoints=300), descriptor, None)
    with schema_kept(database, schema) as kept:
        return extract_into(
            ColmapFeatureSink(database, images, attrs, schema=kept), images, descriptor
        )


@pytest.mark.parametrize("schema", [3, 4])
def test_extract_into_a_database_stores_readable_descriptors(
    posed_scene, random_weights_dir, tmp_path, schema
):
    images = posed_scene / "images"
    detector = make_detector("dog", max_keypoints=300)
    sift = load_descriptor("sift")
    database = tmp_path / "sift.db"
    extract_in_schema(database, images, sift, schema)
    assert read_schema(database).schema == schema
    assert has_only_colmap3_tables(database) == (schema == 3)
    source = ColmapFeatureSource(database)
    assert source.names() == sorted(p.name for p in images.iterdir())
    features = source.read("view02.png")
    with pycolmap.Database.open(str(database)) as db:
        image = db.read_image_with_name("view02.png")
        stored = db.read_descriptors(image.image_id)
        assert stored.type == pycolmap.FeatureExtractorType.SIFT and stored.data.dtype == np.uint8
        assert db.read_camera(image.camera_id).width == 320
        kp = db.read_keypoints(image.image_id)
    image = read_image(images / "view02.png")
    fresh = sift.describe(image, detector.detect(image))
    np.testing.assert_array_equal(stored.data, np.clip(np.round(512 * fresh), 0, 255))
    np.testing.assert_allclose(features.keypoints, kp - 0.5, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1, atol=1e-5)
    assert (features.descriptors @ fresh.T).diagonal().min() > 0.99

    source.close()

    gift = load_descriptor("gift", "cpu", random_weights_dir)
    database = tmp_path / "gift.db"
    report = extract_in_schema(database, images, gift, schema)
    assert len(report.done) == 5
    # Schema 3 has no descriptor type: the provenance says the rows are float32 bytes.
    assert ("type" in database_tables(database)["descriptors"]) == (schema == 4)
    source = ColmapFeatureSource(database)
    assert source.attrs["descriptor"] == "gift" and source.attrs["weights_sha256"] == gift.sha256
    image = read_image(images / "view03.png")
    expected = gift.describe(image, detector.detect(image))
    np.testing.assert_array_equal(source.read("view03.png").descriptors, expected)  # exact floats
    source.close()

    # A rerun resumes (nothing redone); other settings are refused.
    again = extract_into(
        ColmapFeatureSink(database, images, provenance(detector, gift, None)), images, gift
    )
    assert len(again.done) == 0 and len(again.skipped) == 5
    with pytest.raises(OutputMismatchError, match="descriptor='gift', not 'sift'"):
        ColmapFeatureSink(database, images, provenance(detector, sift, None))


def test_match_a_database_in_place(posed_scene, tmp_path):
    images = posed_scene / "images"
    detector, sift = make_detector("dog", max_keypoints=300), load_descriptor("sift")
    database = tmp_path / "db.db"
    extract_into(
        ColmapFeatureSink(database, images, provenance(detector, sift, None)), images, sift
    )
    source = ColmapFeatureSource(database)
    pairs = pairs_exhaustive(source.names())
    counts = {n: s[0] for n, s in source.shapes().items()}
    report = match_pairs(source, pairs, [ColmapMatchSink(database, counts)])
    assert report.done == 10 and min(report.num_matches) > 30
    with pycolmap.Database.open(str(database)) as db:
        assert db.num_matched_image_pairs() == 10 and db.num_verified_image_pairs() == 10
        configs = {g.config for g in db.read_two_view_geometries()[1]}
        assert UNDEFINED not in configs
    again = match_pairs(source, pairs, [ColmapMatchSink(database, counts)])
    assert (again.done, again.skipped) == (0, 10)
    with pytest.raises(MatchInputError, match=r"keypoints differ .*view00.png \(\d+ vs 7\)"):
        ColmapMatchSink(database, {**counts, "view00.png": 7})
    with pytest.raises(MatchInputError, match="not in the database: nope.png"):
        ColmapMatchSink(database, {"nope.png": 3})
    source.close()


def test_overwrite_replaces_the_database_only_when_done(posed_scene, tmp_path):
    images = posed_scene / "images"
    detector, sift = make_detector("dog", max_keypoints=100), load_descriptor("sift")
    database = tmp_path / "db.db"
    extract_into(
        ColmapFeatureSink(database, images, provenance(detector, sift, None)), images, sift
    )
    before = database.read_bytes()
    sink = ColmapFeatureSink(database, images, provenance(detector, sift, None), overwrite=True)
    assert sink.done_names() == set()  # starts afresh...
    assert database.read_bytes() == before  # ...but the old database is untouched
    extract_into(sink, images, sift)
    with pycolmap.Database.open(str(database)) as db:
        assert db.num_images() == 5
    assert not (tmp_path / "db.db.overwrite").exists()
    with pytest.raises(ColmapError, match="no such database"):
        ColmapFeatureSource(tmp_path / "missing.db")

    foreign = tmp_path / "colmap.db"  # keypoints from someone else (COLMAP's own SIFT, say)
    with pycolmap.Database.open(str(foreign)) as db:
        camera_id = db.write_camera(pycolmap.Camera(model="PINHOLE", width=320, height=240))
        image_id = db.write_image(pycolmap.Image(name="view00.png", camera_id=camera_id))
        db.write_keypoints(image_id, np.zeros((3, 2), np.float32))
    with pytest.raises(OutputMismatchError, match="keypoints that gift did not write"):
        ColmapFeatureSink(foreign, images, provenance(detector, sift, None))


def test_intrinsics_file_comments_and_bad_text(tmp_path):
    good = tmp_path / "intrinsics.txt"
    good.write_text("# name model w h params\n\n  view00.png PINHOLE 64 48 50 50 32 24\n")
    cameras = read_intrinsics(good)
    assert list(cameras) == ["view00.png"] and list(cameras["view00.png"].params) == [
        50,
        50,
        32,
        24,
    ]
    bad = tmp_path / "binary.txt"
    bad.write_bytes(b"\xff\xfe view00.png")
    with pytest.raises(ColmapError, match="binary.txt: not a text intrinsics file"):
        read_intrinsics(bad)


def test_a_second_output_gets_only_what_it_lacks(posed_scene, tmp_path):
    """``extract -o f.h5 --database d.db`` after ``-o f.h5``: the images go into the new
    database and the features file, which has them all, is left as it was."""
    from giftcli import ExtractSettings, extract

    images, out, database = posed_scene / "images", tmp_path / "f.h5", tmp_path / "d.db"
    settings = ExtractSettings("sift", max_keypoints=100)
    assert len(extract(images, out, settings).done) == 5
    before = out.read_bytes()
    both = extract(images, out, settings, colmap_db=database)
    assert (len(both.done), len(both.skipped)) == (5, 0)  # described again, for the database
    assert out.read_bytes() == before
    source = ColmapFeatureSource(database)
    assert source.names() == sorted(p.name for p in images.iterdir())
    source.close()
    again = extract(images, out, settings, colmap_db=database)
    assert (len(again.done), len(again.skipped)) == (0, 5)
