"""``--cluster`` on one machine: images/s of one process against a local Dask cluster, and
the driver's merge cost.

Run by ``make bench`` (``python benchmarks/cluster.py``). Throughput: whole ``gift
extract`` processes over ``--images`` 480x360 photos, with their start-up (the cluster's
too) and without it (the time of a run on the first image alone taken off). The photos
are the wallpapers of ``make data`` where they are there, else crops of the demo scene's
views; gift with the shipped weights (``--precision auto``), 1024 DoG keypoints. One
process computes with torch's threads (one per core); the cluster runs ``--workers``
worker processes of one thread each. The two outputs are compared.

Merge cost: the driver's merge of a finished shard of 1000 images (their features
repeated) into a new features file and into a new COLMAP database, and of 1000 pairs'
matches into a matches file, each with its sink's close (its final commit).
docs/performance.md records a run.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
from speed import cpu_description

from giftcli.cluster.merge import merge_features, merge_matches
from giftcli.io.colmap.schema import schema_kept
from giftcli.io.colmap.sinks import ColmapFeatureSink
from giftcli.io.hdf5 import (
    H5FeatureSink,
    H5MatchSink,
    features_datasets,
    names_to_pair,
    read_features,
)
from giftcli.io.images import read_image
from giftcli.io.staged_h5 import list_h5_names, read_attrs
from giftcli.matching.match_pairs import match_provenance
from giftcli.matching.mutual_nn import MatchConfig, mutual_nn_match

ROOT = Path(__file__).resolve().parents[1]
WALLPAPERS = ROOT / "data" / "train_images.txt"
DEMO_VIEWS = ROOT / "benchmarks" / "demo_scene" / "images"
SIZE = (480, 360)
MERGED = 1000


def write_photos(folder: Path, count: int) -> str:
    """``count`` 480x360 photos into ``folder``; returns where they came from."""
    folder.mkdir(parents=True)
    names = [n for n in WALLPAPERS.read_text().split() if n] if WALLPAPERS.is_file() else []
    if len(names) >= count:
        photos = [cv2.resize(read_image(ROOT / "data" / "wallpapers" / n), SIZE) for n in names]
        source = f"the first {count} wallpapers of {WALLPAPERS.relative_to(ROOT)}"
    else:  # crops of the demo views at a grid of offsets
        views = [read_image(p) for p in sorted(DEMO_VIEWS.glob("*.jpg"))]
        offsets = [(x, y) for x in range(0, 161, 32) for y in range(0, 121, 40)]
        photos = [v[y : y + SIZE[1], x : x + SIZE[0]] for x, y in offsets for v in views]
        source = f"480x360 crops of the {len(views)} demo views (no data/: `make data`)"
    for i, photo in enumerate(photos[:count]):
        cv2.imwrite(str(folder / f"{i:03d}.jpg"), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    return source


def extract_seconds(folder: Path, out: Path, options: list[str]) -> float:
    """Wall time of one whole ``gift extract`` process."""
    command = [sys.executable, "-m", "giftcli", "extract", str(folder), "-o", str(out)]
    start = time.perf_counter()
    subprocess.run([*command, "--max-keypoints", "1024", "-q", *options], check=True)
    return time.perf_counter() - start


def rates(tmp: Path, label: str, options: list[str]) -> tuple[float, float, float]:
    """(images/s of the whole process, start-up seconds, images/s after start-up): the
    start-up is the time of a run on the first image alone."""
    folder = tmp / "images"
    count = len(list(folder.iterdir()))
    (tmp / "first.txt").write_text(sorted(p.name for p in folder.iterdir())[0] + "\n")
    first = ["--image-list", str(tmp / "first.txt")]
    startup = extract_seconds(folder, tmp / f"{label}-first.h5", [*first, *options])
    total = extract_seconds(folder, tmp / f"{label}.h5", options)
    return count / total, startup, (count - 1) / (total - startup)


def compare(path: Path, reference: Path) -> str:
    """How far the cluster's features are from the single process's."""
    names = list_h5_names(reference)
    assert list_h5_names(path) == names, "the cluster's output has other images"
    same_keypoints, worst = 0, 0.0
    for name in names:
        got, want = read_features(path, name), read_features(reference, name)
        if np.array_equal(got.keypoints, want.keypoints):
            same_keypoints += 1
            worst = max(worst, float(np.abs(got.descriptors - want.descriptors).max(initial=0)))
    return (
        f"{same_keypoints}/{len(names)} images with identical keypoints, descriptors "
        f"within {worst:.1e} there"
    )


def repeated_shard(features: Path, shard: Path) -> list[str]:
    """A shard file of :data:`MERGED` images: the features of ``features`` repeated."""
    names = list_h5_names(features)
    merged = [f"{i:04d}.jpg" for i in range(MERGED)]
    with h5py.File(shard, "w") as f:
        for i, name in enumerate(merged):
            group = f.create_group(name)
            datasets = features_datasets(read_features(features, names[i % len(names)]))
            for key, value in datasets.items():
                group.create_dataset(key, data=value)
    return merged


def merge_costs(features: Path, tmp: Path) -> dict[str, float]:
    """Seconds the driver takes to merge :data:`MERGED` images (or pairs) per output."""
    attrs = read_attrs(features)
    shard = tmp / "shard.h5"
    names = repeated_shard(features, shard)
    costs = {}
    start = time.perf_counter()
    sink = H5FeatureSink(tmp / "merged.h5", attrs)
    merge_features(shard, names, sink)
    sink.close()
    costs["features file"] = time.perf_counter() - start
    database = tmp / "merged.db"
    start = time.perf_counter()
    with schema_kept(database) as schema:
        sink = ColmapFeatureSink(database, tmp / "no-images", attrs, schema=schema)
        merge_features(shard, names, sink)
        sink.close()
    costs["COLMAP database"] = time.perf_counter() - start
    pairs = [(names[i], names[i + 1]) for i in range(MERGED)[:-1]] + [(names[-1], names[0])]
    with h5py.File(tmp / "pairs.h5", "w") as f:
        for name0, name1 in pairs:
            matches0, scores0 = mutual_nn_match(
                read_features(shard, name0).descriptors, read_features(shard, name1).descriptors
            )
            group = f.create_group(names_to_pair(name0, name1))
            group.create_dataset("matches0", data=matches0.astype(np.int32))
            group.create_dataset("matching_scores0", data=scores0.astype(np.float32))
    start = time.perf_counter()
    sink = H5MatchSink(tmp / "matches.h5", match_provenance(attrs, MatchConfig()))
    merge_matches(tmp / "pairs.h5", pairs, [sink])
    sink.close()
    costs["matches file (1000 pairs)"] = time.perf_counter() - start
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=52, help="photos to extract (50+)")
    parser.add_argument("--workers", type=int, default=2, help="local cluster worker processes")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        source = write_photos(tmp / "images", args.images)
        spec = f"local:{args.workers}"
        one = rates(tmp, "one", [])
        many = rates(tmp, "cluster", ["--cluster", spec])
        agreement = compare(tmp / "cluster.h5", tmp / "one.h5")
        precision = read_attrs(tmp / "one.h5")["precision"]
        costs = merge_costs(tmp / "one.h5", tmp)
    print(
        f"cluster speed: gift extract of {args.images} photos ({source}), gift {precision}, "
        "1024 DoG keypoints, whole processes"
    )
    print(f"  CPU: {cpu_description()}, {os.cpu_count()} cores")
    print(f"  load average {load_before:.1f} -> {os.getloadavg()[0]:.1f}")
    print("  images/s of the whole process; start-up (a run on 1 image); images/s after it")
    for label, (rate, startup, net) in (("1 process", one), (f"--cluster {spec}", many)):
        print(f"  {label:<18} {rate:5.2f} images/s  {startup:5.1f} s  {net:5.2f} images/s")
    print(
        f"  cluster / 1 process: {many[0] / one[0]:.2f}x whole, "
        f"{many[2] / one[2]:.2f}x after start-up"
    )
    print(f"  cluster vs 1 process: {agreement}")
    for output, seconds in costs.items():
        print(f"  merge of {MERGED} images into a {output}: {seconds:.2f} s")


if __name__ == "__main__":
    main()
