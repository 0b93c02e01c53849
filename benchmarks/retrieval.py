"""Retrieval pairs (``gift pairs --retrieval K``) against exhaustive pairs on the posed scenes
and the demo scene.

The 8 images of the demo scene and the 36 of the three posed scenes of
``benchmarks/posed_scenes.py`` (``zoom4x``, ``roll360``, ``view60``: rendered from ``make
data``'s wallpapers) make one unordered collection. gift-dw features (DoG, 2048 keypoints, as
``benchmarks/demo.py``), every pair matched and verified by COLMAP (``import_colmap``):
the pairs with 100 or more verified matches are the ones retrieval must find. For K = 20
(the bar) and smaller K, the share of them among the retrieval pairs; for K = 20 also the
images ``gift reconstruct`` registers from the retrieval pairs' matches against the
exhaustive ones (the four scenes do not connect, so each reconstruction spends minutes
trying to join them). Run: ``python benchmarks/retrieval.py`` (``--no-reconstruct``: the
shares alone, about 10 minutes on 2 cores; the reconstructions take longer).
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
from giftcli.matching.pairs import read_pairs
from giftcli.sfm.reconstruction import ReconstructionError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "benchmarks" / "demo_scene" / "images"
MAX_KEYPOINTS = 2048
MIN_VERIFIED = 100
KS = (20, 5, 3)
RECONSTRUCT_K = 20
"""The K whose pairs are also reconstructed (the bar's); the smaller K give recall only."""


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


def registered(
    features: Path, matches: Path, pairs: Path, images: Path, out: Path, reconstruct: bool
) -> str:
    """Import (and verify) the matches of ``pairs`` into ``out/db.db``; the images ``gift
    reconstruct`` registers from them, or "not run"."""
    database = giftcli.import_colmap(features, matches, out / "db.db", images, pairs=pairs)
    if not reconstruct:
        return "not run"
    try:
        model = giftcli.reconstruct(database.database, images, out / "model", num_threads=2)
    except ReconstructionError as e:
        return f"none ({e})"
    return f"{model.num_registered}/{model.num_images} in {model.num_models} model(s)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=ROOT / "data" / "wallpapers", help="make data's wallpapers"
    )
    parser.add_argument(
        "--no-reconstruct", action="store_true", help="the share of the pairs found only"
    )
    args = parser.parse_args()
    reconstruct = not args.no_reconstruct
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        images = collection(tmp / "images", tmp / "scenes", args.data)
        settings = giftcli.ExtractSettings("gift-dw", max_keypoints=MAX_KEYPOINTS)
        start = time.perf_counter()
        features = giftcli.extract(images, tmp / "features.h5", settings).output
        extract_s = time.perf_counter() - start
        everything = giftcli.make_pairs(features, tmp / "exhaustive.txt")
        matches = giftcli.match(features, tmp / "matches.h5", pairs=tmp / "exhaustive.txt").output
        (tmp / "all").mkdir()
        base = registered(
            features, matches, tmp / "exhaustive.txt", images, tmp / "all", reconstruct
        )
        counts = verified_matches(tmp / "all" / "db.db")
        strong = {p for p, n in counts.items() if n >= MIN_VERIFIED}
        rows = []
        for k in KS:
            start = time.perf_counter()
            retrieved = giftcli.make_pairs(features, tmp / f"k{k}.txt", retrieval=k)
            seconds = time.perf_counter() - start
            found = strong & {frozenset(p) for p in read_pairs(tmp / f"k{k}.txt")}
            model = "not run"
            if k == RECONSTRUCT_K and reconstruct:
                (tmp / f"k{k}").mkdir()
                pairs = tmp / f"k{k}.txt"
                model = registered(features, matches, pairs, images, tmp / f"k{k}", reconstruct)
            rows.append((k, len(retrieved), len(found), seconds, model))
    scenes = sorted({n.split("/")[0] for p in everything for n in p})
    print(
        f"retrieval pairs: {len(scenes)} scenes ({', '.join(scenes)}), "
        f"{len({n for p in everything for n in p})} images, gift-dw DoG {MAX_KEYPOINTS}"
    )
    print(f"  CPU: {cpu_description()}, {os.cpu_count()} cores; extraction {extract_s:.0f} s")
    print(f"  exhaustive: {len(everything)} pairs, {len(strong)} with {MIN_VERIFIED}+ verified")
    print(f"    matches; reconstruct registers {base}")
    for k, count, found, seconds, model in rows:
        share = found / len(strong) if strong else 1.0
        print(
            f"  K = {k:2d}: {count:3d} pairs ({seconds:.1f} s), {found}/{len(strong)} "
            f"= {share:.0%} of the {MIN_VERIFIED}+ pairs; reconstruct registers {model}"
        )


if __name__ == "__main__":
    main()
