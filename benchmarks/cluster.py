"""``--cluster`` on one machine: images/s of one process against a local Dask cluster, the
driver's merge cost, and a generated collection end to end.

Run by ``make bench`` (``python benchmarks/cluster.py``). Throughput: whole ``gift
extract`` processes over ``--images`` 480x360 photos, with their start-up (the cluster's
too) and without it (the time of a run on the first image alone taken off). The photos
are the wallpapers of ``make data`` where they are there, else crops of the demo scene's
views; gift with the shipped weights (``--precision auto``), 1024 DoG keypoints. One
process computes with torch's threads (one per core); the cluster runs ``--workers``
worker processes of one thread each. The two outputs are compared.

Merge cost: the driver's merge of finished shards, as the workers leave them, into new
outputs (each sink's ``put_file`` per shard, then its close, the final commit): 1000
images (the features above, repeated) in shards of 16 into a features file and into a
COLMAP database, against a plain h5py copy of the same arrays into a fresh file; and
``--pairs`` pairs' matches in shards of 500 into a matches file.

End to end: generated collections of ``--collection`` sizes (320x240 views made from the
training pool, four of each photo), each through ``gift extract --cluster`` (1024 DoG
keypoints), retrieval pairs (K = ``--retrieval``, in this process), ``gift match
--cluster`` and ``gift import-colmap``, with each stage's time; the cost per item from
the difference of the two largest sizes (the start-ups cancel out), and from it the
projection to ``--project`` images on 16, 64 and 256 one-core workers.
``--end-to-end-only`` skips the rest; the default sizes run in a few minutes on 2 cores
(``--collection 1000 3000`` for the large run). docs/performance.md records runs.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import h5py
import numpy as np
from speed import cpu_description

from giftcli.cluster.driver import EXTRACT_SHARD_SIZE, MATCH_SHARD_SIZE
from giftcli.io.colmap.schema import schema_kept
from giftcli.io.colmap.sinks import ColmapFeatureSink
from giftcli.io.features_file import H5FeatureSink, features_datasets, iter_features, read_features
from giftcli.io.h5_reading import list_h5_names, read_attrs
from giftcli.io.images import read_image
from giftcli.io.matches_file import H5MatchSink, names_to_pair
from giftcli.matching.match_pairs import match_provenance
from giftcli.matching.mutual_nn import MatchConfig, mutual_nn_match
from giftcli.matching.pairs import make_pairs
from giftcli.types import Pair

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
"""``make data``'s folder: ``train_images.txt`` names the training pool in ``wallpapers/``."""
DEMO_VIEWS = ROOT / "benchmarks" / "demo_scene" / "images"
SIZE = (480, 360)
MERGED = 1000
PLAIN = f"plain h5py copy of {MERGED} images' arrays into a fresh file"


def pool(data: Path) -> list[Path]:
    """The training pool's photos (none without ``make data``)."""
    listing = data / "train_images.txt"
    names = listing.read_text().split() if listing.is_file() else []
    return [data / "wallpapers" / n for n in names if n]


def write_photos(folder: Path, count: int, data: Path) -> str:
    """``count`` 480x360 photos into ``folder``; returns where they came from."""
    folder.mkdir(parents=True)
    photos = pool(data)
    if len(photos) >= count:
        photos = [cv2.resize(read_image(p), SIZE) for p in photos[:count]]
        source = f"the first {count} wallpapers of data/train_images.txt"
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


def write_shard(path: Path, groups: dict[str, dict[str, np.ndarray]], attrs: dict) -> None:
    """A finished shard file as a worker leaves it (the output's layout)."""
    with h5py.File(path, "w") as f:
        f.attrs.update(attrs)
        for name, datasets in groups.items():
            group = f.create_group(name)
            for key, value in datasets.items():
                group.create_dataset(key, data=value)


def feature_shards(features: Path, tmp: Path) -> list[tuple[Path, list[str]]]:
    """:data:`MERGED` images (the features of ``features`` repeated) in shards of
    ``EXTRACT_SHARD_SIZE``, as the cluster's extraction tasks leave them."""
    names = list_h5_names(features)
    datasets = [features_datasets(f) for _, f in iter_features(features, names)]
    attrs = read_attrs(features)
    merged = [f"{i:05d}.jpg" for i in range(MERGED)]
    shards = []
    for start in range(0, MERGED, EXTRACT_SHARD_SIZE):
        part = merged[start : start + EXTRACT_SHARD_SIZE]
        path = tmp / f"features-{start:05d}.h5"
        write_shard(path, {n: datasets[int(n[:5]) % len(datasets)] for n in part}, attrs)
        shards.append((path, part))
    return shards


def match_shards(features: Path, tmp: Path, count: int) -> list[tuple[Path, list[Pair]]]:
    """``count`` pairs of :data:`MERGED` images, each with the next ones (an image's
    pairs together, as sequential, exhaustive and retrieval pairs come), their matches
    those of the pairs of ``features`` repeated, in shards of ``MATCH_SHARD_SIZE``, as
    the cluster's matching tasks leave them."""
    names = list_h5_names(features)
    descriptors = [f.descriptors for _, f in iter_features(features, names)]
    matched = [mutual_nn_match(descriptors[i - 1], descriptors[i]) for i in range(len(names))]
    images = [f"{i:05d}.jpg" for i in range(MERGED)]
    per = -(-count // MERGED)
    pairs = [(a, images[(i + d) % MERGED]) for i, a in enumerate(images) for d in range(1, per + 1)]
    pairs = pairs[:count]
    assert len(set(map(frozenset, pairs))) == count, "too many pairs for MERGED images"
    attrs = match_provenance(read_attrs(features), MatchConfig())
    shards = []
    for start in range(0, count, MATCH_SHARD_SIZE):
        part = pairs[start : start + MATCH_SHARD_SIZE]
        groups = {}
        for k, (name0, name1) in enumerate(part, start):
            matches0, scores0 = matched[k % len(matched)]
            groups[names_to_pair(name0, name1)] = {
                "matches0": matches0.astype(np.int32),
                "matching_scores0": scores0.astype(np.float32),
            }
        path = tmp / f"matches-{start:07d}.h5"
        write_shard(path, groups, attrs)
        shards.append((path, part))
    return shards


def plain_copy(shards: list[tuple[Path, list[str]]], out: Path) -> None:
    """A plain h5py copy of the shards' arrays into a fresh file: each dataset read and
    written with ``create_dataset``, no sync."""
    with h5py.File(out, "w") as dst:
        for path, names in shards:
            with h5py.File(path, "r") as src:
                for name in names:
                    group = dst.create_group(name)
                    for key, value in src[name].items():
                        group.create_dataset(key, data=value[()])


@contextlib.contextmanager
def timed(costs: dict, what: str, items: int) -> Iterator[None]:
    """Put ``(wall seconds, CPU seconds of this process, items)`` of the block in
    ``costs[what]`` (the CPU time tells this process's cost on a machine others share)."""
    wall, cpu = time.perf_counter(), time.process_time()
    yield
    costs[what] = (time.perf_counter() - wall, time.process_time() - cpu, items)


def merge_costs(features: Path, tmp: Path, pairs: int) -> dict[str, tuple[float, float, int]]:
    """:func:`timed` costs of the driver's merge of finished shards (``put_file`` of
    each, then the sink's close: its final commit) into each kind of output, and of the
    plain copy of the features shards' arrays (:func:`plain_copy`)."""
    attrs = read_attrs(features)
    shards = feature_shards(features, tmp)
    costs: dict = {}
    with timed(costs, PLAIN, MERGED):
        plain_copy(shards, tmp / "plain.h5")
    with timed(costs, "features file", MERGED):
        sink = H5FeatureSink(tmp / "merged.h5", attrs)
        for path, names in shards:
            sink.put_file(path, names)
        sink.close()
    with timed(costs, "COLMAP database", MERGED), schema_kept(tmp / "merged.db") as schema:
        sink = ColmapFeatureSink(tmp / "merged.db", tmp / "no-images", attrs, schema=schema)
        for path, names in shards:
            sink.put_file(path, names)
        sink.close()
    shards = match_shards(features, tmp, pairs)
    with timed(costs, "matches file", pairs):
        sink = H5MatchSink(tmp / "matches.h5", match_provenance(attrs, MatchConfig()))
        for path, part in shards:
            sink.put_file(path, part)
        sink.close()
    return costs


def print_merge_costs(costs: dict[str, tuple[float, float, int]]) -> None:
    plain_wall, plain_cpu, _ = costs[PLAIN]
    for what, (wall, cpu, items) in costs.items():
        unit = "pairs" if what == "matches file" else "images"
        into = "" if what == PLAIN else f"merge of {items} {unit} into a "
        line = (
            f"  {into}{what}: {wall:.2f} s ({items / wall:.0f} {unit}/s), "
            f"CPU {cpu:.2f} s ({items / cpu:.0f} {unit}/CPU-s)"
        )
        if what == "features file":
            line += f"; {wall / plain_wall:.2f}x the plain copy ({cpu / plain_cpu:.2f}x in CPU)"
        print(line)


def write_collection(folder: Path, count: int, data: Path, seed: int = 0) -> None:
    """``count`` 320x240 views made from the training pool (``data/train_images.txt``),
    four of each photo (random crops with a rotation up to 30 deg and a zoom up to 1.5x,
    so that each view has true neighbours); the demo views where there is no pool."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    photos = pool(data) or sorted(DEMO_VIEWS.glob("*.jpg"))
    photo, current = None, -1
    for i in range(count):
        if i // 4 != current:  # a new photo every 4 views
            current = i // 4
            photo = cv2.resize(read_image(photos[current % len(photos)]), (960, 720))
        angle, zoom = rng.uniform(-30, 30), rng.uniform(1.0, 1.5)
        centre = rng.uniform([320, 240], [640, 480])
        warp = cv2.getRotationMatrix2D(tuple(centre), angle, zoom)
        warp[:, 2] += np.array([160, 120]) - centre
        view = cv2.warpAffine(photo, warp, (320, 240), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"{i:05d}.jpg"), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))


def gift_seconds(*args: object) -> float:
    """Wall time of one whole ``gift`` process."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "giftcli", *map(str, args), "-q"], check=True)
    return time.perf_counter() - start


def end_to_end(
    tmp: Path, count: int, workers: int, k: int, data: Path
) -> dict[str, tuple[float, int]]:
    """``{stage: (seconds, items)}`` of a collection of ``count`` views through extract
    (--cluster), retrieval pairs (in this process), match (--cluster) and import-colmap."""
    images, out = tmp / f"views{count}", tmp / f"run{count}"
    write_collection(images, count, data)
    out.mkdir()
    spec = ["--cluster", f"local:{workers}"]
    stages = {}
    extract = ["extract", images, "-o", out / "f.h5", "--max-keypoints", 1024, *spec]
    stages["extract"] = (gift_seconds(*extract), count)
    start = time.perf_counter()
    pairs = make_pairs(out / "f.h5", out / "pairs.txt", retrieval=k)
    stages[f"retrieval pairs (K = {k})"] = (time.perf_counter() - start, count)
    match = ["match", out / "f.h5", "--pairs", out / "pairs.txt", "-o", out / "m.h5", *spec]
    stages["match"] = (gift_seconds(*match), len(pairs))
    imported = ["import-colmap", out / "f.h5", out / "m.h5", "--database", out / "db.db"]
    stages["import-colmap (verification)"] = (gift_seconds(*imported), len(pairs))
    return stages


def print_end_to_end(sizes: list[int], runs: list[dict], workers: int, target: int, k: int):
    """Each stage's time at each size, its cost per item from the difference of the two
    largest (start-up left out), and the projection to ``target`` images."""
    small, large = runs[-2], runs[-1]
    print(f"  end to end, --cluster local:{workers}, {', '.join(map(str, sizes))} images:")
    for stage in large:
        times = ", ".join(f"{run[stage][0]:.1f} s ({run[stage][1]} items)" for run in runs)
        (t0, n0), (t1, n1) = small[stage], large[stage]
        per_item = (t1 - t0) / (n1 - n0) if n1 != n0 else t1 / n1
        items = target * (k if stage in ("match", "import-colmap (verification)") else 1)
        if per_item <= 0:
            print(f"    {stage:<30} {times}; the larger run was faster: no projection")
            continue
        print(f"    {stage:<30} {times}; {per_item * 1e3:.2f} ms an item here")
        if stage.startswith("retrieval"):
            linear, square = t1 * target / n1, t1 * (target / n1) ** 2
            print(
                f"      -> {target} images: {linear / 3600:.2f} h if it stays linear, "
                f"{square / 3600:.1f} h if it were all the exact search (quadratic)"
            )
        elif stage.startswith("import"):
            print(f"      -> {items} pairs in one process: {items * per_item / 3600:.1f} h")
        else:
            hours = [items * per_item * workers / n / 3600 for n in (16, 64, 256)]
            print(
                f"      -> {items} items on 16 / 64 / 256 one-core workers: "
                + " / ".join(f"{h:.1f}" for h in hours)
                + " h"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=52, help="photos to extract (50+)")
    parser.add_argument("--workers", type=int, default=2, help="local cluster worker processes")
    parser.add_argument("--pairs", type=int, default=20000, help="pairs merged into a matches file")
    parser.add_argument(
        "--collection",
        type=int,
        nargs="+",
        default=[100, 200],
        help="end-to-end runs on generated collections of these sizes (e.g. 1000 3000)",
    )
    parser.add_argument("--retrieval", type=int, default=20, help="K of the retrieval pairs")
    parser.add_argument("--project", type=int, default=100_000, help="images to project to")
    parser.add_argument("--end-to-end-only", action="store_true", help="skip the rest")
    parser.add_argument("--data", type=Path, default=DATA, help="make data's folder")
    parser.add_argument(
        "--merge-only", type=Path, metavar="FEATURES", help="only the merge, of these features"
    )
    args = parser.parse_args()
    if args.merge_only:
        with tempfile.TemporaryDirectory() as tmp:
            costs = merge_costs(args.merge_only, Path(tmp), args.pairs)
        print(f"cluster merge of shards made from {args.merge_only}")
        print(f"  CPU: {cpu_description()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
        print_merge_costs(costs)
        return
    if not args.end_to_end_only:
        extraction_and_merge(args)
    with tempfile.TemporaryDirectory() as tmp:
        sizes = sorted(args.collection)
        runs = [end_to_end(Path(tmp), n, args.workers, args.retrieval, args.data) for n in sizes]
    print("cluster end to end: 320x240 views of the training pool (of the demo views without")
    print("  data/), 4 of each photo, 1024 DoG keypoints, the shipped weights")
    print(f"  CPU: {cpu_description()}, {os.cpu_count()} cores")
    print_end_to_end(sizes, runs, args.workers, args.project, args.retrieval)


def extraction_and_merge(args: argparse.Namespace) -> None:
    """One process against the cluster on ``args.images`` photos, and the merge costs."""
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        source = write_photos(tmp / "images", args.images, args.data)
        spec = f"local:{args.workers}"
        one = rates(tmp, "one", [])
        many = rates(tmp, "cluster", ["--cluster", spec])
        agreement = compare(tmp / "cluster.h5", tmp / "one.h5")
        precision = read_attrs(tmp / "one.h5")["precision"]
        costs = merge_costs(tmp / "one.h5", tmp, args.pairs)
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
    print_merge_costs(costs)


if __name__ == "__main__":
    main()
