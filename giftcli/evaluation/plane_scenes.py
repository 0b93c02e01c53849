"""Synthetic posed scenes: textured planar quads rendered from known pinhole cameras.

Used by the tests and by the script that renders the bundled demo scene. Each quad
carries a texture whose outer corners (top-left, top-right, bottom-right,
bottom-left) are placed at four coplanar world points; every pixel shows the nearest
quad (a per-pixel depth test), or a flat background. Rendering is supersampled and
area-averaged, so edges and textures are antialiased. Poses follow COLMAP's
conventions (see :mod:`giftcli.evaluation.ground_truth`); the rendered images are ordinary images,
whose pixel-centre coordinates are the COLMAP coordinates minus 0.5.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..io.images import write_jpeg
from .ground_truth import PosedImage, pinhole, write_colmap_model


@dataclass(frozen=True)
class TexturedQuad:
    """A planar quad in the world showing ``texture`` ((H, W, 3) uint8 RGB)."""

    texture: np.ndarray
    corners: np.ndarray  # (4, 3) world points of the texture's TL, TR, BR, BL corners


def look_at(
    center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world ``(R, t)`` of a camera at ``center`` looking at ``target``.

    ``up`` is the world direction that appears upwards in the image (image y points
    down, so the default suits a world whose y axis points down, like the cameras').
    """
    center = np.asarray(center, np.float64)
    forward = np.asarray(target, np.float64) - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ center


def render_view(
    quads: list[TexturedQuad],
    camera: PosedImage,
    background: float = 110.0,
    supersample: int = 2,
) -> np.ndarray:
    """Render the quads as seen by a pinhole ``camera`` -> (H, W, 3) uint8 RGB.

    Raises:
        ValueError: a quad reaches behind the camera (it would not project as a quad).
    """
    s = supersample
    K = camera.calibration_matrix()
    K_s = np.diag([s, s, 1.0]) @ K  # exact for corner-origin (COLMAP) coordinates
    K_s_inv = np.linalg.inv(K_s)
    w, h = camera.width * s, camera.height * s
    image = np.full((h, w, 3), background, np.float32)
    zbuf = np.full((h, w), np.inf, np.float32)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ K_s_inv.T  # z component is 1
    for quad in quads:
        corners_cam = quad.corners @ camera.R.T + camera.t
        if np.any(corners_cam[:, 2] <= 1e-3):
            raise ValueError("a textured quad reaches behind the camera")
        projected = corners_cam @ K_s.T
        image_corners = projected[:, :2] / projected[:, 2:3] - 0.5  # pixel-centre coords
        th, tw = quad.texture.shape[:2]
        texture_corners = np.array(
            [[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]]
        )
        H = cv2.getPerspectiveTransform(
            texture_corners.astype(np.float32), image_corners.astype(np.float32)
        )
        colour = cv2.warpPerspective(
            quad.texture, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        ).astype(np.float32)
        inside = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(inside, np.round(image_corners * 16).astype(np.int32), 1, shift=4)
        normal = np.cross(corners_cam[1] - corners_cam[0], corners_cam[3] - corners_cam[0])
        with np.errstate(divide="ignore"):
            depth = (normal @ corners_cam[0]) / (rays @ normal)
        front = (inside > 0) & (depth > 0) & (depth < zbuf)
        zbuf[front] = depth[front]
        image[front] = colour[front]
    small = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return np.clip(np.round(small), 0, 255).astype(np.uint8)


def room_corner_quads(textures: list[np.ndarray], depth: float = 6.0) -> list[TexturedQuad]:
    """A floor, a back wall, a side wall and a free-standing panel (four textures).

    World axes: x right, y down (the floor is at y = 1), z away from the cameras,
    which :func:`orbit_cameras` places around z = 0 looking at the back wall.
    """
    if len(textures) != 4:
        raise ValueError(f"room_corner_quads needs 4 textures, got {len(textures)}")
    back, side, floor, panel = textures
    z = depth
    return [
        TexturedQuad(back, np.array([[-3, -3, z], [3, -3, z], [3, 1, z], [-3, 1, z]], float)),
        TexturedQuad(side, np.array([[-3, -3, 2.5], [-3, -3, z], [-3, 1, z], [-3, 1, 2.5]], float)),
        TexturedQuad(floor, np.array([[-3, 1, z], [3, 1, z], [3, 1, 2.5], [-3, 1, 2.5]], float)),
        TexturedQuad(
            panel,
            np.array(
                [[0.2, -0.6, z - 2.2], [1.6, -0.6, z - 1.6], [1.6, 1, z - 1.6], [0.2, 1, z - 2.2]],
                float,
            ),
        ),
    ]


def orbit_cameras(
    count: int,
    width: int,
    height: int,
    focal: float,
    spread: float = 1.2,
    target: tuple[float, float, float] = (0.0, -0.2, 5.0),
    max_roll_deg: float = 0.0,
    prefix: str = "view",
    extension: str = ".png",
    rolls_deg: Sequence[float] | None = None,
) -> list[PosedImage]:
    """``count`` cameras on an arc of half-width ``spread`` around the origin, all
    looking at ``target``, with small height changes (so the views are not coplanar)
    and a roll about the optical axis from ``-max_roll_deg`` to ``+max_roll_deg``.

    ``rolls_deg`` (view i rolled by ``rolls_deg[i]``) replaces the alternating roll.
    """
    if rolls_deg is not None and len(rolls_deg) != count:
        raise ValueError(f"rolls_deg has {len(rolls_deg)} values for {count} cameras")
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    cameras = []
    for i, a in enumerate(np.linspace(-1.0, 1.0, count)):
        center = np.array([spread * a, 0.15 * np.sin(3.0 * a), 0.4 * (1 - a * a)])
        R, _ = look_at(center, target)
        roll_deg = rolls_deg[i] if rolls_deg is not None else max_roll_deg * a * (-1) ** i
        roll = np.radians(roll_deg)
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
        cameras.append(pinhole(f"{prefix}{i:02d}{extension}", K, R, -R @ center, width, height))
    return cameras


def write_posed_scene(
    quads: list[TexturedQuad],
    cameras: list[PosedImage],
    output: Path,
    noise_sigma: float = 1.5,
    jpeg_quality: int = 92,
    seed: int = 0,
) -> None:
    """Render every camera's view into ``output/images`` (JPEG, Gaussian sensor noise of
    ``noise_sigma`` grey levels before compression) and the cameras as a COLMAP text
    model into ``output/sparse``: a posed sequence for ``gift pose-eval``."""
    rng = np.random.default_rng(seed)
    (output / "images").mkdir(parents=True, exist_ok=True)
    for camera in cameras:
        view = render_view(quads, camera).astype(np.float32)
        view += rng.normal(0.0, noise_sigma, view.shape).astype(np.float32)
        picture = np.clip(np.round(view), 0, 255).astype(np.uint8)
        write_jpeg(output / "images" / camera.name, picture, jpeg_quality)
    write_colmap_model(output / "sparse", cameras)
