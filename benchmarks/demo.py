"""``make demo``: the whole pipeline on the bundled posed scene, GIFT next to SIFT.

For each descriptor: extract (DoG keypoints), exhaustive pairs, mutual-NN matching,
import into a COLMAP database with the known intrinsics, incremental mapping, and
relative-pose evaluation against the ground truth. Prints one table with a column
per descriptor and writes a match picture (inliers green, outliers red). Everything
goes to ``results/demo/`` (replaced on each run).

GIFT needs trained weights (the shipped ones, or ``--weights DIR``); without them the
SIFT column is still computed and the demo exits with status 1, saying why.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import giftcli
from giftcli.evaluation.ground_truth import load_ground_truth
from giftcli.evaluation.pictures import draw_matches
from giftcli.evaluation.pose_metrics import TABLE_ROWS, format_table
from giftcli.io.colmap.cameras import CameraOptions
from giftcli.io.images import write_png
from giftcli.io.matches_file import read_pair_matches
from giftcli.model.weights import WeightsError
from giftcli.sfm.reconstruction import ReconstructionError
from giftcli.sfm.relative_pose import DEFAULT_ESTIMATOR, estimate_relative_pose

ROOT = Path(__file__).resolve().parents[1]
SCENE = Path(__file__).resolve().parent / "demo_scene"
DESCRIPTORS = ("sift", giftcli.ExtractSettings().descriptor, "gift")
MAX_KEYPOINTS = 2048
PICTURE_PAIR = ("view01.jpg", "view05.jpg")
MODEL_ROWS = (
    ("verified pairs (COLMAP)", "verified_pairs", "{:.0f}"),
    ("images registered", "registered", "{}"),
    ("3D points", "points", "{:.0f}"),
)


def write_intrinsics(path: Path, cameras: dict) -> None:
    """The ground-truth cameras in the ``--intrinsics`` format of ``gift import-colmap``."""
    lines = [
        f"{c.name} {c.model} {c.width} {c.height} {' '.join(f'{p:.6f}' for p in c.params)}"
        for c in cameras.values()
    ]
    path.write_text("\n".join(lines) + "\n")


def run_descriptor(name: str, out: Path, weights: Path | None) -> dict:
    """The pipeline for one descriptor; returns its pose summary plus model numbers."""
    image_dir, cameras = load_ground_truth(SCENE)
    out.mkdir(parents=True)
    settings = giftcli.ExtractSettings(name, max_keypoints=MAX_KEYPOINTS)
    features = giftcli.extract(image_dir, out / "features.h5", settings, weights=weights).output
    giftcli.make_pairs(features, out / "pairs.txt")
    matches = giftcli.match(
        features, out / "matches.h5", pairs=out / "pairs.txt", descriptor=name
    ).output

    write_intrinsics(out / "intrinsics.txt", cameras)
    imported = giftcli.import_colmap(
        features,
        matches,
        out / "database.db",
        image_dir,
        cameras=CameraOptions(intrinsics=out / "intrinsics.txt"),
    )
    try:
        model = giftcli.reconstruct(imported.database, image_dir, out / "model", num_threads=2)
        registered, points = f"{model.num_registered}/{model.num_images}", model.num_points3D
    except ReconstructionError as e:
        logging.getLogger("giftcli").warning("%s: %s", name, e)
        registered, points = f"0/{len(cameras)}", 0

    poses = giftcli.evaluate_poses(SCENE, out / "pose", features=features, matches=matches)
    draw_pair(features, matches, cameras, image_dir, out.parent / f"matches-{name}.png")
    return {
        **poses.summaries[SCENE.name],
        "verified_pairs": imported.num_verified_pairs,
        "registered": registered,
        "points": points,
    }


def draw_pair(features: Path, matches: Path, cameras: dict, image_dir: Path, path: Path) -> None:
    """Match picture of :data:`PICTURE_PAIR`, inliers of the essential-matrix estimate green."""
    n0, n1 = PICTURE_PAIR
    k0 = giftcli.read_features(features, n0).keypoints
    k1 = giftcli.read_features(features, n1).keypoints
    idx, _ = read_pair_matches(matches, n0, n1, (k0, k1))
    p0, p1 = k0[idx[:, 0]], k1[idx[:, 1]]
    pose = estimate_relative_pose(p0, p1, cameras[n0].to_pycolmap(), cameras[n1].to_pycolmap())
    picture = draw_matches(
        giftcli.read_image(image_dir / n0),
        giftcli.read_image(image_dir / n1),
        p0,
        p1,
        pose.inlier_mask,
        300,
    )
    write_png(path, picture)


def shown(path: Path) -> Path:
    """``path`` relative to the checkout when it is inside it (as the docs show it)."""
    path = path.resolve()
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, help="weights folder with a manifest.json")
    parser.add_argument("--output", type=Path, default=ROOT / "results" / "demo")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="demo: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    shutil.rmtree(args.output, ignore_errors=True)
    columns, missing = {}, {}
    for name in DESCRIPTORS:
        try:
            columns[name] = run_descriptor(name, args.output / name, args.weights)
        except WeightsError as e:
            missing[name] = str(e)
    print(f"Relative pose on {SCENE.relative_to(ROOT)} (28 pairs, DoG {MAX_KEYPOINTS} keypoints,")
    print(f"mutual NN, {DEFAULT_ESTIMATOR} essential matrix at 1 px; errors in degrees)\n")
    print(format_table(columns, TABLE_ROWS + MODEL_ROWS))
    print(
        f"\nmatch pictures ({PICTURE_PAIR[0]}, {PICTURE_PAIR[1]}): "
        + ", ".join(str(shown(args.output / f"matches-{n}.png")) for n in columns)
    )
    for name, why in missing.items():
        print(f"\n{name}: not run: {why}", file=sys.stderr)
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
