"""Render the posed demo scene shipped in ``benchmarks/demo_scene/``.

Four photos from Debian's ``opencv-doc`` package (OpenCV's sample data, Apache-2.0 /
BSD-3-Clause) texture the floor, walls and a panel of a room corner
(:func:`giftcli.evaluation.plane_scenes.room_corner_quads`), seen by 8 cameras on an arc.
The output holds the JPEG views in ``images/`` and their exact cameras as a COLMAP
text model in ``sparse/``. Reproduce it with::

    apt-get download opencv-doc && dpkg -x opencv-doc_*.deb /tmp/opencv-doc
    python benchmarks/make_demo_scene.py /tmp/opencv-doc/usr/share/doc/opencv-doc/examples/data

The photos are test material for evaluation; none of them is used for training.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from giftcli.evaluation.plane_scenes import orbit_cameras, room_corner_quads, write_posed_scene
from giftcli.io.images import read_image
from giftcli.runtime.atomic import atomic_write_text

TEXTURES = ("graf1.png", "leuvenA.jpg", "aero1.jpg", "board.jpg")
"""Back wall, side wall, floor, panel (files of opencv-doc's examples/data)."""
SOURCE_PACKAGE = "opencv-doc 4.6.0+dfsg-12 (Debian), usr/share/doc/opencv-doc/examples/data"
WIDTH, HEIGHT, FOCAL, VIEWS = 640, 480, 520.0, 8
MAX_ROLL_DEG = 30.0  # in-plane rotations between views, which GIFT is built for
NOISE_SIGMA = 1.5  # grey levels of sensor-like noise, before JPEG compression
JPEG_QUALITY = 92

README = """# Demo scene (rendered, posed)

{views} views ({width}x{height}, PINHOLE f={focal:g} px, rolled by up to {roll:g} deg) of a
room corner whose floor, walls and panel show photos from {package}: {textures}.
Made by `benchmarks/make_demo_scene.py` (see its docstring to reproduce it); the photos
are OpenCV sample data (Apache-2.0 / BSD-3-Clause).

- `images/`: the views, JPEG (Gaussian noise sigma {noise} before compression).
- `sparse/`: the exact cameras as a COLMAP text model (cam_from_world, COLMAP conventions).
  No 3D points: it is ground truth for `gift pose-eval`, not a reconstruction.
"""


def render_scene(source: Path, output: Path, seed: int = 0) -> None:
    """Render the views and write images, ground truth and a README into ``output``."""
    textures = [read_image(source / name) for name in TEXTURES]
    cameras = orbit_cameras(
        VIEWS, WIDTH, HEIGHT, FOCAL, max_roll_deg=MAX_ROLL_DEG, extension=".jpg"
    )
    quads = room_corner_quads(textures)
    if output.exists():
        shutil.rmtree(output)
    write_posed_scene(quads, cameras, output, NOISE_SIGMA, JPEG_QUALITY, seed)
    atomic_write_text(
        output / "README.md",
        README.format(
            views=VIEWS,
            width=WIDTH,
            height=HEIGHT,
            focal=FOCAL,
            package=SOURCE_PACKAGE,
            textures=", ".join(TEXTURES),
            noise=NOISE_SIGMA,
            roll=MAX_ROLL_DEG,
        ),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="opencv-doc's examples/data folder")
    parser.add_argument(
        "--output", type=Path, default=Path(__file__).parent / "demo_scene", help="scene folder"
    )
    args = parser.parse_args()
    render_scene(args.source, args.output)
    print(f"wrote {VIEWS} views and their cameras to {args.output}")


if __name__ == "__main__":
    main()
