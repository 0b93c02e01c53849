"""The two posed benchmark scenes of ``make bench``: ``zoom`` and ``rolled``.

Both are the room corner of :func:`giftcli.evaluation.plane_scenes.room_corner_quads` textured with
four held-out validation wallpapers (:data:`TEXTURES`, never trained on) and seen by 8
cameras on an arc (640x480), rendered with sensor noise and JPEG compression:

- ``zoom``: the camera moves towards and away from a back wall with panels, a floor
  strip and a side wall in front of it (:func:`zoom_quads`), at distances 6, 2, 4.5,
  1.5, 6, 3, 1.5, 4.5 m from the wall (with small sideways and height changes), so that
  consecutive views see the wall 2-4x larger or smaller;
- ``rolled``: the camera rolls about its optical axis by 0, 135, 270, 45, 180, 315, 90,
  225 deg, so consecutive views differ by 135 deg and the set covers the full circle.

Evaluated on consecutive pairs (7 per scene) with ``gift pose-eval``'s code.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from giftcli import __version__
from giftcli.evaluation.ground_truth import PosedImage, pinhole
from giftcli.evaluation.plane_scenes import (
    TexturedQuad,
    look_at,
    orbit_cameras,
    room_corner_quads,
    write_posed_scene,
)
from giftcli.io.images import read_image
from giftcli.runtime.atomic import atomic_write_text

TEXTURES = (
    "usr/share/backgrounds/mate/abstract/Elephants.jpg",
    "usr/share/wallpapers/BytheWater/contents/images/2560x1600.jpg",
    "usr/share/backgrounds/mate/nature/RainDrops.jpg",
    "usr/share/backgrounds/mate/nature/Wood.jpg",
)
"""Back wall, side wall, floor, panel: images of benchmarks/validation_images.txt."""
VIEWS, WIDTH, HEIGHT, FOCAL = 8, 640, 480, 420.0
TEXTURE_SIZE = (1920, 1280)
WALL_DISTANCES = (6.0, 2.0, 4.5, 1.5, 6.0, 3.0, 1.5, 4.5)
ROLLS_DEG = tuple(float(135 * i % 360) for i in range(VIEWS))
SCENES = {"zoom": {"wall_distances": WALL_DISTANCES}, "rolled": {"rolls_deg": ROLLS_DEG}}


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


def zoom_cameras() -> list[PosedImage]:
    """Cameras at :data:`WALL_DISTANCES` from the back wall (z = 6), facing it."""
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])
    cameras = []
    for i, distance in enumerate(WALL_DISTANCES):
        x, y = -1.2 + 0.5 * np.sin(2.0 * i), -0.3 + 0.15 * np.cos(3.0 * i)
        R, t = look_at(np.array([x, y, 6 - distance]), (-1.2, -0.4, 6.0))
        cameras.append(pinhole(f"view{i:02d}.jpg", K, R, t, WIDTH, HEIGHT))
    return cameras


def scene_cameras(name: str) -> list[PosedImage]:
    """The cameras of scene ``name`` (a key of :data:`SCENES`)."""
    if name == "zoom":
        return zoom_cameras()
    return orbit_cameras(VIEWS, WIDTH, HEIGHT, FOCAL, extension=".jpg", rolls_deg=ROLLS_DEG)


def build_scenes(data: Path, out: Path) -> dict[str, Path]:
    """Render both scenes under ``out`` from the wallpapers in ``data`` (kept while their
    recipe is unchanged)."""
    recipe = {
        "textures": list(TEXTURES),
        "scenes": json.loads(json.dumps(SCENES)),
        "camera": [VIEWS, WIDTH, HEIGHT, FOCAL],
        "gift_version": __version__,
    }
    recipe_path = out / "recipe.json"
    paths = {name: out / name for name in SCENES}
    cached = recipe_path.is_file() and json.loads(recipe_path.read_text()) == recipe
    if cached and all((p / "sparse").is_dir() for p in paths.values()):
        return paths
    images = [
        cv2.resize(read_image(data / name), TEXTURE_SIZE, interpolation=cv2.INTER_AREA)
        for name in TEXTURES
    ]
    for seed, name in enumerate(SCENES):
        shutil.rmtree(paths[name], ignore_errors=True)
        quads = zoom_quads(images) if name == "zoom" else room_corner_quads(images)
        write_posed_scene(quads, scene_cameras(name), paths[name], seed=seed)
    atomic_write_text(recipe_path, json.dumps(recipe, indent=2) + "\n")
    return paths
