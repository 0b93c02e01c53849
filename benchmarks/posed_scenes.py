"""Relative pose on posed scenes (``make bench``): one table per scene, every descriptor of
the registry and every estimator.

The scenes are the bundled demo scene (benchmarks/demo_scene, 8 views, 28 pairs) and three
rendered ones, each 12 views (640x480, PINHOLE f = 420 px, sensor noise, JPEG) evaluated on
all 66 pairs, textured with held-out validation wallpapers (benchmarks/validation_images.txt,
never trained on) and rendered at bench time into ``results/posed_scenes/`` (seeded, so a
rerender is the same; kept while the recipe is unchanged):

- ``zoom4x``: the back wall with panels, a floor strip and a side wall of
  :func:`zoom_quads`, from 12 distances between 1.5 and 6 m: pairs differ by 1.1-4x in scale;
- ``roll360``: the room corner of :func:`giftcli.evaluation.plane_scenes.room_corner_quads` from an
  arc of cameras rolled by multiples of the golden angle (137.5 deg): pairs differ by any
  in-plane rotation;
- ``view60``: the room corner closed by a right wall, from 12 upright cameras on a circle
  around a point of the room, 0-60 deg apart in viewing direction.

Every row of :data:`ROWS` (a detector and a descriptor) is extracted with ``gift pose-eval``'s
code (DoG keypoints, :data:`MAX_KEYPOINTS` per image at full size, mutual nearest neighbours)
and its matches scored with every estimator of :data:`giftcli.sfm.relative_pose.ESTIMATORS` at
1 px. A row whose detector or descriptor is not registered, or whose weights are missing, is
printed as skipped with the reason. Writes ``results/posed_scenes.{md,json}`` and
``results/scenes.json`` (the default estimator's summaries, read by compare_runs.py).
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import json
import shutil
import time
from pathlib import Path

import click
import cv2
import numpy as np

from giftcli import __version__
from giftcli.cli.network_options import precision_option
from giftcli.cli.options import device_option, weights_option
from giftcli.cli.policy import fail, setup_logging
from giftcli.evaluation.ground_truth import PosedImage, pinhole
from giftcli.evaluation.plane_scenes import (
    TexturedQuad,
    look_at,
    orbit_cameras,
    room_corner_quads,
    write_posed_scene,
)
from giftcli.evaluation.pose_eval import PoseEvalConfig, evaluate_poses
from giftcli.features.descriptors import load_descriptor
from giftcli.features.detectors import DETECTORS
from giftcli.features.presets import ExtractSettings
from giftcli.io.images import ImageError, read_image
from giftcli.model.registry import DESCRIPTORS
from giftcli.model.weights import WeightsError
from giftcli.runtime.atomic import atomic_write_text
from giftcli.sfm.relative_pose import ESTIMATORS

ROWS: list[tuple[str, str]] = list(
    dict.fromkeys([*(("dog", name) for name in DESCRIPTORS), ("xfeat", "xfeat"), ("dog", "xfeat")])
)
"""(detector, descriptor) rows: every registered descriptor at DoG keypoints, and XFeat with
its own detector and at DoG keypoints (skipped while not registered)."""

ROOT = Path(__file__).resolve().parents[1]
DEMO_SCENE = ROOT / "benchmarks" / "demo_scene"
MAX_KEYPOINTS = 1024
VIEWS, WIDTH, HEIGHT, FOCAL = 12, 640, 480, 420.0
TEXTURE_SIZE = (1920, 1280)
TEXTURES = {
    "zoom4x": (
        "usr/share/backgrounds/mate/abstract/Elephants.jpg",
        "usr/share/wallpapers/BytheWater/contents/images/2560x1600.jpg",
        "usr/share/backgrounds/mate/nature/RainDrops.jpg",
        "usr/share/backgrounds/mate/nature/Wood.jpg",
    ),
    "roll360": (
        "usr/share/wallpapers/OneStandsOut/contents/images/2560x1600.jpg",
        "usr/share/backgrounds/mate/nature/LadyBird.jpg",
        "usr/share/backgrounds/mate/nature/GreenMeadow.jpg",
        "usr/share/wallpapers/MilkyWay/contents/images/5120x2880.png",
    ),
    "view60": (
        "usr/share/wallpapers/SafeLanding/contents/images/5120x2880.jpg",
        "usr/share/backgrounds/mate/nature/TwoWings.jpg",
        "usr/share/backgrounds/mate/nature/FreshFlower.jpg",
        "usr/share/backgrounds/mate/nature/Blinds.jpg",
        "usr/share/backgrounds/gnome/pixels-l.webp",
    ),
}
"""Per scene: back wall, side wall, floor, panel (and right wall): validation images."""
WALL_DISTANCES = tuple(float(d) for d in np.round(np.geomspace(6.0, 1.5, VIEWS), 4))
ROLLS_DEG = tuple(float(round(137.5 * i % 360, 1)) for i in range(VIEWS))
VIEW_ANGLES_DEG = tuple(float(a) for a in np.round(np.linspace(-30, 30, VIEWS), 3))
SCENE_SETTINGS = {
    "zoom4x": {"wall_distances": WALL_DISTANCES},
    "roll360": {"rolls_deg": ROLLS_DEG},
    "view60": {"view_angles_deg": VIEW_ANGLES_DEG, "radius": 4.0, "target": [0, -0.2, 4.5]},
}


def zoom_quads(textures: list[np.ndarray]) -> list[TexturedQuad]:
    """A back wall (z = 6) with five panels 0.25-0.9 m in front of it, a floor strip and
    a side wall, all beyond z = 5 so that cameras up to 1.5 m from the wall see them all."""
    back, side, floor, panel = textures

    def quad(texture, x0, y0, x1, y1, z0, z1):
        corners = [[x0, y0, z0], [x1, y0, z1], [x1, y1, z1], [x0, y1, z0]]
        return TexturedQuad(texture, np.array(corners, float))

    return [
        quad(back, -3, -3, 3, 1, 6, 6),
        TexturedQuad(side, np.array([[-3, -3, 5], [-3, -3, 6], [-3, 1, 6], [-3, 1, 5]], float)),
        TexturedQuad(floor, np.array([[-3, 1, 6], [3, 1, 6], [3, 1, 5], [-3, 1, 5]], float)),
        quad(panel, -1.7, -0.5, -0.9, 0.6, 5.1, 5.3),
        quad(side, -2.3, -1.3, -1.6, -0.6, 5.5, 5.4),
        quad(floor, -0.8, -1.2, -0.2, -0.5, 5.75, 5.6),
        quad(panel, -2.2, 0.0, -1.8, 0.8, 5.3, 5.6),
        quad(side, -0.7, 0.1, 0.0, 0.8, 5.6, 5.35),
    ]


def view_quads(textures: list[np.ndarray]) -> list[TexturedQuad]:
    """The room corner with a right wall (x = 3), so that cameras turned 30 deg either way
    see walls, not the background."""
    right = TexturedQuad(
        textures[4], np.array([[3, -3, 6], [3, -3, 2.5], [3, 1, 2.5], [3, 1, 6]], float)
    )
    return [*room_corner_quads(textures[:4]), right]


def calibration() -> np.ndarray:
    return np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])


def zoom_cameras() -> list[PosedImage]:
    """Cameras at :data:`WALL_DISTANCES` from the back wall (z = 6), facing it, with
    sideways and height changes in proportion to the distance (so the near ones stay in
    front of every quad)."""
    cameras = []
    for i, distance in enumerate(WALL_DISTANCES):
        x = -1.2 + 0.1 * distance * np.sin(2.0 * i)
        y = -0.3 + 0.03 * distance * np.cos(3.0 * i)
        R, t = look_at(np.array([x, y, 6 - distance]), (-1.2, -0.4, 6.0))
        cameras.append(pinhole(f"view{i:02d}.jpg", calibration(), R, t, WIDTH, HEIGHT))
    return cameras


def view_cameras() -> list[PosedImage]:
    """Upright cameras on a circle around the target, at :data:`VIEW_ANGLES_DEG` about the
    vertical, looking at it, with small height changes."""
    settings = SCENE_SETTINGS["view60"]
    target = np.asarray(settings["target"], float)
    cameras = []
    for i, angle in enumerate(np.radians(VIEW_ANGLES_DEG)):
        offset = np.array([np.sin(angle), 0.2 * np.sin(3.0 * i), -np.cos(angle)])
        center = target + settings["radius"] * offset
        R, t = look_at(center, target)
        cameras.append(pinhole(f"view{i:02d}.jpg", calibration(), R, t, WIDTH, HEIGHT))
    return cameras


def scene_views(name: str, textures: list[np.ndarray]):
    """The quads and cameras of rendered scene ``name``."""
    if name == "zoom4x":
        return zoom_quads(textures), zoom_cameras()
    if name == "roll360":
        cameras = orbit_cameras(VIEWS, WIDTH, HEIGHT, FOCAL, extension=".jpg", rolls_deg=ROLLS_DEG)
        return room_corner_quads(textures), cameras
    return view_quads(textures), view_cameras()


def build_scenes(data: Path, out: Path) -> dict[str, Path]:
    """Render the scenes of :data:`TEXTURES` under ``out`` from the wallpapers in ``data``
    (kept while their recipe is unchanged); returns their folders."""
    recipe = {
        "textures": {k: list(v) for k, v in TEXTURES.items()},
        "scenes": json.loads(json.dumps(SCENE_SETTINGS)),
        "camera": [VIEWS, WIDTH, HEIGHT, FOCAL],
        "texture_size": list(TEXTURE_SIZE),
        "gift_version": __version__,
    }
    recipe_path = out / "recipe.json"
    paths = {name: out / name for name in TEXTURES}
    cached = recipe_path.is_file() and json.loads(recipe_path.read_text()) == recipe
    if cached and all((p / "sparse").is_dir() for p in paths.values()):
        return paths
    for seed, (name, files) in enumerate(TEXTURES.items()):
        textures = [
            cv2.resize(read_image(data / f), TEXTURE_SIZE, interpolation=cv2.INTER_AREA)
            for f in files
        ]
        shutil.rmtree(paths[name], ignore_errors=True)
        quads, cameras = scene_views(name, textures)
        write_posed_scene(quads, cameras, paths[name], seed=seed)
    atomic_write_text(recipe_path, json.dumps(recipe, indent=2) + "\n")
    return paths


def row_label(detector: str, descriptor: str) -> str:
    """``descriptor`` at DoG keypoints, ``descriptor@detector`` at others."""
    return descriptor if detector == "dog" else f"{descriptor}@{detector}"


def skip_reason(detector: str, descriptor: str, device: str, weights: Path | None) -> str | None:
    """Why a row cannot run (not registered, weights missing), or None."""
    if detector not in DETECTORS:
        return f"detector {detector!r} is not registered (have {', '.join(DETECTORS)})"
    if descriptor not in DESCRIPTORS:
        return f"descriptor {descriptor!r} is not registered"
    try:
        load_descriptor(descriptor, device, weights)
    except (WeightsError, ValueError) as e:
        return str(e)
    return None


def evaluate_row(
    scene: Path, work: Path, settings: ExtractSettings, base: PoseEvalConfig
) -> dict[str, dict]:
    """Extract and match once, score with every estimator: {estimator: summary}."""
    summaries = {}
    features = matches = None
    for estimator in ESTIMATORS:
        config = PoseEvalConfig(
            pairs="all",
            estimator=estimator,
            extraction=settings,
            weights=base.weights,
            device=base.device,
            precision=base.precision,
        )
        report = evaluate_poses(
            scene, work / estimator, config, features=features, matches=matches, overwrite=True
        )
        if features is None:  # made by the first estimator's run (evaluate_sequence's names)
            features = work / estimator / f"features-{settings.descriptor}.h5"
            matches = work / estimator / f"matches-{settings.descriptor}.h5"
        summaries[estimator] = report.summaries[scene.name]
    return summaries


def percent(value: float) -> str:
    return "-" if value != value else f"{100 * value:.1f}"


def scene_table(rows: dict[str, dict[str, dict]]) -> str:
    """Markdown: a row per (detector, descriptor); per estimator AUC@5/10/20 (%), mean /
    median rotation error (deg) and failed pairs."""
    head = ["descriptor"]
    for estimator in ESTIMATORS:
        head += [f"{estimator} AUC@5/10/20", "R mean / med", "failed"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for label, by_estimator in rows.items():
        cells = [label]
        for estimator in ESTIMATORS:
            s = by_estimator[estimator]
            cells += [
                " / ".join(percent(s[f"auc_{t}deg"]) for t in (5, 10, 20)),
                f"{s['mean_err_R_deg']:.2f} / {s['median_err_R_deg']:.3f}",
                str(s["num_failed"]),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def estimator_means(tables: dict[str, dict[str, dict[str, dict]]]) -> str:
    """Per estimator: AUC@5/10/20 averaged over every scene and row, and how many of the
    (scene, row) cells it has the best AUC@5 in (ties count for each)."""
    cells = [rows for scene in tables.values() for rows in scene.values()]
    lines = ["| estimator | mean AUC@5/10/20 | best AUC@5 in |", "|---|---:|---:|"]
    for estimator in ESTIMATORS:
        means = [np.mean([c[estimator][f"auc_{t}deg"] for c in cells]) for t in (5, 10, 20)]
        best = sum(
            c[estimator]["auc_5deg"] >= max(c[e]["auc_5deg"] for e in ESTIMATORS) for c in cells
        )
        lines.append(
            f"| {estimator} | {' / '.join(percent(m) for m in means)} | {best} of {len(cells)} |"
        )
    return "\n".join(lines)


@click.command()
@click.option(
    "--data",
    type=click.Path(file_okay=False, path_type=Path),
    default=ROOT / "data" / "wallpapers",
    show_default=True,
    help="the unpacked wallpaper packages (`make data`)",
)
@click.option(
    "--results",
    type=click.Path(file_okay=False, path_type=Path),
    default=ROOT / "results",
    show_default=True,
)
@weights_option
@device_option
@precision_option
@click.option("--descriptors", help="comma-separated: only the rows of these descriptors")
@click.option("--scenes", help="comma-separated: only these scenes (demo, zoom4x, ...)")
@click.option("-q", "--quiet", is_flag=True, help="no progress messages")
def main(
    data: Path,
    results: Path,
    weights: Path | None,
    device: str,
    precision: str,
    descriptors: str | None,
    scenes: str | None,
    quiet: bool,
) -> None:
    """Pose AUC and rotation errors per scene, descriptor and estimator."""
    setup_logging(quiet)
    start = time.perf_counter()
    wanted = {n.strip() for n in descriptors.split(",")} if descriptors else None
    try:
        names = [n.strip() for n in scenes.split(",")] if scenes else ["demo", *TEXTURES]
        unknown = sorted(set(names) - {"demo", *TEXTURES})
        if unknown:
            fail(f"--scenes: unknown {', '.join(unknown)}; choose from demo, {', '.join(TEXTURES)}")
        paths = {"demo": DEMO_SCENE}
        if set(names) & set(TEXTURES):
            if not data.is_dir():
                fail(f"{data}: not a directory; run `make data` to unpack the wallpapers")
            paths.update(build_scenes(data, results / "posed_scenes"))
        paths = {n: paths[n] for n in names}
        rows, skipped = [], {}
        for detector, descriptor in ROWS:
            if wanted is not None and descriptor not in wanted:
                continue
            reason = skip_reason(detector, descriptor, device, weights)
            if reason:
                skipped[row_label(detector, descriptor)] = reason
            else:
                rows.append((detector, descriptor))
        tables: dict[str, dict[str, dict[str, dict]]] = {}
        base = PoseEvalConfig(weights=weights, device=device, precision=precision)
        for scene, path in paths.items():
            for detector, descriptor in rows:
                label = row_label(detector, descriptor)
                if not quiet:
                    click.echo(f"posed_scenes: {scene}: {label}", err=True)
                settings = ExtractSettings(descriptor, detector, MAX_KEYPOINTS, resize_max=0)
                work = results / "posed_scenes" / f"{scene}-eval" / label
                tables.setdefault(scene, {})[label] = evaluate_row(path, work, settings, base)
    except (ImageError, ValueError) as e:
        fail(str(e))
    default = PoseEvalConfig().estimator
    document = [
        f"Posed scenes: DoG {MAX_KEYPOINTS} keypoints per image at full size, mutual NN, "
        "all pairs, RANSAC at 1 px; AUC in %, rotation errors in deg, a failed pair counts "
        "as 180 deg.\n"
    ]
    for scene, table in tables.items():
        pairs = next(iter(next(iter(table.values())).values()))["num_pairs"]
        document.append(f"## {scene} ({pairs} pairs)\n\n{scene_table(table)}\n")
    if tables:
        document.append(f"## Estimators over every scene and row\n\n{estimator_means(tables)}\n")
    document += [f"{label}: not run: {why}" for label, why in skipped.items()]
    text = "\n".join(document) + "\n"
    atomic_write_text(results / "posed_scenes.md", text)
    doc = {"max_keypoints": MAX_KEYPOINTS, "tables": tables, "skipped": skipped}
    atomic_write_text(results / "posed_scenes.json", json.dumps(doc, indent=2) + "\n")
    by_default = {
        scene: {label: s[default] for label, s in table.items()} for scene, table in tables.items()
    }
    atomic_write_text(results / "scenes.json", json.dumps(by_default, indent=2) + "\n")
    click.echo(text)
    click.echo(f"posed_scenes.py: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
