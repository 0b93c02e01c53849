"""Retrieval pairs (``gift pairs --retrieval K``) against exhaustive pairs on the posed scenes
and the demo scene.

The 8 images of the demo scene and the 36 of the three posed scenes of
``benchmarks/posed_scenes.py`` (``zoom4x``, ``roll360``, ``view60``: rendered from ``make
data``'s wallpapers) make one unordered collection. gift-dw features (DoG, 2048 keypoints, as
``benchmarks/demo.py``), every pair matched and verified by COLMAP (``import_colmap``):
the pairs with 100 or more verified matches are the ones retrieval must find. For K = 20
(the bar) and smaller K, the share of them among the retrieval pairs, and the pairs across
scenes that verification let through. Then ``gift reconstruct`` per scene: the images it
registers from the scene's exhaustive pairs against those from the scene's share of the
collection's retrieval pairs (the four scenes do not connect, and a mapper given all of
them spends most of its time trying to join them). Run: ``python benchmarks/retrieval.py``
(about 10 minutes on 2 cores; ``--no-reconstruct``: the shares alone).
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import argparse
import contextlib
import os
import sqlite3
import tempfile
import time
from pathlib import Path

from posed_scenes import build_scenes
from speed import cpu_description

import giftcli
from giftcli.matching.pairs import write_pairs
from giftcli.sfm.reconstruction import ReconstructionError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "benchmarks" / "demo_scene" / "images"
MAX_KEYPOINTS = 2048
MIN_VERIFIED = 100
KS = (20, 5, 3)


def collection(folder: Path, scenes: Path, data: Path) -> Path:
    """The images of the four scenes as ``SCENE/NAME`` links in ``folder`` (the posed
    scenes rendered into ``scenes`` from the wallpapers in ``data``, if there)."""
    sources = {"demo": DEMO}
    if data.is_dir():
        sources.update({name: path / "images" for name, path in build_scenes(data, scenes).items()})
    for scene, images in sources.items():
        (folder / scene).mkdir(parents=True)
        for image in sorted(images.glob("*.jpg")):
            (folder / scene / image.name).symlink_to(image.resolve())
    return folder


def verified_matches(database: Path) -> dict[frozenset, int]:
    """``{pair: number of verified matches}`` of a COLMAP database's two-view geometries."""
    with contextlib.closing(sqlite3.connect(database)) as con:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        rows = con.execute("SELECT pair_id, rows FROM two_view_geometries").fetchall()
    out = {}
    for pair_id, count in rows:
        id1, id0 = pair_id % 2147483647, pair_id // 2147483647
        out[frozenset((names[id0], names[id1]))] = count
    return out


def reconstruct_scene(features: Path, matches: Path, pairs: list, images: Path, out: Path) -> str:
    """Import (and verify) ``pairs`` into ``out/db.db`` and reconstruct: the images of the
    pairs that ``gift reconstruct`` registers."""
    out.mkdir(parents=True)
    write_pairs(out / "pairs.txt", pairs)
    database = giftcli.import_colmap(
        features, matches, out / "db.db", images, pairs=out / "pairs.txt"
    )
    names = {n for p in pairs for n in p}
    try:
        model = giftcli.reconstruct(database.database, images, out / "model", num_threads=2)
    except ReconstructionError as e:
        return f"none of {len(names)} ({e})"
    return f"{model.num_registered}/{len(names)} ({model.num_models} model(s))"


def scene_of(name: str) -> str:
    return name.split("/")[0]


def across_scenes(pairs, counts: dict[frozenset, int]) -> list[int]:
    """The verified match counts of those ``pairs`` (frozensets) that join two scenes."""
    return [counts[p] for p in pairs if len({scene_of(n) for n in p}) > 1 and counts.get(p)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=ROOT / "data" / "wallpapers", help="make data's wallpapers"
    )
    parser.add_argument(
        "--no-reconstruct", action="store_true", help="the share of the pairs found only"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        images = collection(tmp / "images", tmp / "scenes", args.data)
        settings = giftcli.ExtractSettings("gift-dw", max_keypoints=MAX_KEYPOINTS)
        start = time.perf_counter()
        features = giftcli.extract(images, tmp / "features.h5", settings).output
        extract_s = time.perf_counter() - start
        everything = giftcli.make_pairs(features, tmp / "exhaustive.txt")
        matches = giftcli.match(features, tmp / "matches.h5", pairs=tmp / "exhaustive.txt").output
        giftcli.import_colmap(features, matches, tmp / "all.db", images)
        counts = verified_matches(tmp / "all.db")
        strong = {p for p, n in counts.items() if n >= MIN_VERIFIED}
        false_links = across_scenes(counts, counts)
        rows, retrieved = [], {}
        for k in KS:
            start = time.perf_counter()
            retrieved[k] = giftcli.make_pairs(features, tmp / f"k{k}.txt", retrieval=k)
            seconds = time.perf_counter() - start
            picked = {frozenset(p) for p in retrieved[k]}
            rows.append(
                (k, len(picked), len(strong & picked), across_scenes(picked, counts), seconds)
            )
        scenes = sorted({scene_of(n) for p in everything for n in p})
        models = []
        for scene in scenes if not args.no_reconstruct else []:
            cells = []
            for label, pairs in (
                ("exhaustive", everything),
                *((f"K = {k}", retrieved[k]) for k in KS),
            ):
                own = [p for p in pairs if scene_of(p[0]) == scene_of(p[1]) == scene]
                out = tmp / scene / label.replace(" = ", "")
                cells.append(
                    (label, len(own), reconstruct_scene(features, matches, own, images, out))
                )
            models.append((scene, cells))
    print(
        f"retrieval pairs: {len(scenes)} scenes ({', '.join(scenes)}), "
        f"{len({n for p in everything for n in p})} images, gift-dw DoG {MAX_KEYPOINTS}"
    )
    print(f"  CPU: {cpu_description()}, {os.cpu_count()} cores; extraction {extract_s:.0f} s")
    print(
        f"  exhaustive: {len(everything)} pairs, {len(strong)} with {MIN_VERIFIED}+ verified "
        f"matches; {len(false_links)} pairs across scenes verified (at most "
        f"{max(false_links, default=0)} matches)"
    )
    for k, count, found, across, seconds in rows:
        share = found / len(strong) if strong else 1.0
        print(
            f"  K = {k:2d}: {count:3d} pairs ({seconds:.1f} s), {found}/{len(strong)} "
            f"= {share:.0%} of the {MIN_VERIFIED}+ pairs; {len(across)} verified pairs across "
            f"scenes (at most {max(across, default=0)} matches)"
        )
    for scene, cells in models:
        print(
            f"  reconstruct {scene}: "
            + "; ".join(f"{label} ({n} pairs) {r}" for label, n, r in cells)
        )


if __name__ == "__main__":
    main()
