"""Shared fixtures: seeded random weights and deterministic textured images."""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from giftcli.model.descriptor_models import build_model, model_inputs
from giftcli.model.registry import TRAINABLE, architecture
from giftcli.model.weights import (
    WEIGHTS_ENV,
    XFEAT,
    entry_file,
    read_manifest,
    register_weights,
)

SHIPPED_WEIGHTS = Path(__file__).parents[1] / "weights"


def pytest_configure(config: pytest.Config) -> None:
    # One thread, here and in the subprocesses tests start (so that both compute alike):
    # the tests run many small tensor ops, and two OpenMP workers spinning on a busy
    # 2-core machine make them ~10x slower.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@contextlib.contextmanager
def torch_threads(n: int):
    """Within the block: ``n`` intra-op threads here and in subprocesses started from it
    (``OMP_NUM_THREADS``); both restored afterwards."""
    before, env = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
        if env is None:
            del os.environ["OMP_NUM_THREADS"]
        else:
            os.environ["OMP_NUM_THREADS"] = env


@torch.no_grad()
def describe(model, image, xy, sizes=None, angles=None, batched: bool = True) -> np.ndarray:
    """A learned model's descriptors of numpy input, as its ``forward`` gives them
    (``batched=False``: the same parts with the warps described one by one)."""
    inputs = model_inputs(image, xy, sizes, angles)
    if batched:
        return model(*inputs).numpy()
    return model.join(model.read_parts(*inputs, batched=False), in_jobs=True).numpy()


def make_texture(height: int = 240, width: int = 320, seed: int = 0) -> np.ndarray:
    """A deterministic (H, W, 3) uint8 RGB image with blobs, edges and corners at many scales."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        noise = rng.normal(0, 1, (height, width, 3)).astype(np.float32)
        img += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img = (img - img.min()) / (np.ptp(img) + 1e-6) * 200 + 20
    for _ in range(25):
        color = tuple(float(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 25)), color, -1)
        else:
            cv2.rectangle(
                img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), color, -1
            )
    return np.clip(img, 0, 255).astype(np.uint8)


def rotate_clockwise(image: np.ndarray, points: np.ndarray, quarter_turns: int):
    """Rotate an image and points by 90 degrees clockwise on screen, ``quarter_turns`` times."""
    for _ in range(quarter_turns):
        h = image.shape[0]
        image = np.ascontiguousarray(np.rot90(image, -1))
        points = np.stack([h - 1 - points[:, 1], points[:, 0]], axis=1)  # (x, y) -> (h-1-y, x)
    return image, points


def blob_image(
    points: np.ndarray, size: tuple[int, int] = (480, 360), sigma: float = 2.5
) -> np.ndarray:
    """Black RGB image with a Gaussian blob centred (sub-pixel) at each point."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for x, y in points:
        img += np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * sigma**2))
    img = np.clip(img * 250, 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def centroid_near(image: np.ndarray, xy: np.ndarray, radius: int = 8) -> np.ndarray:
    """Intensity centroid of the window of ``image`` around ``xy``."""
    gray = image[..., 0].astype(np.float64)
    x0, y0 = np.round(xy).astype(int)
    win = gray[y0 - radius : y0 + radius + 1, x0 - radius : x0 + radius + 1]
    ys, xs = np.mgrid[y0 - radius : y0 + radius + 1, x0 - radius : x0 + radius + 1]
    return np.array([(win * xs).sum(), (win * ys).sum()]) / win.sum()


def align_to_truth(estimated: dict, truth: dict) -> tuple[np.ndarray, float, np.ndarray]:
    """Similarity (R, s, t) with centre_est ~ s R centre_true + t (rotations from all cameras)."""
    names = sorted(truth)
    M = sum(truth[n].R.T @ estimated[n].R for n in names)  # = sum R_world^T, up to noise
    U, _, Vt = np.linalg.svd(M)
    R_world = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    a = np.array([R_world @ truth[n].center for n in names])
    b = np.array([estimated[n].center for n in names])
    a0, b0 = a - a.mean(0), b - b.mean(0)
    s = (a0 * b0).sum() / (a0**2).sum()
    return R_world, s, b.mean(0) - s * a.mean(0)


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def pose_errors(estimated: dict, truth: dict) -> dict[str, tuple[float, float]]:
    """``{name: (rotation error in degrees, camera-centre error)}`` of a reconstruction
    against the true poses (both ``{name: PosedImage}``) after the similarity alignment;
    centre errors are in units of the largest extent of the true camera centres."""
    R_world, s, t = align_to_truth(estimated, truth)
    extent = np.ptp(np.array([c.center for c in truth.values()]), axis=0).max()
    return {
        name: (
            rotation_deg(estimated[name].R @ R_world @ true.R.T),
            float(np.linalg.norm(s * R_world @ true.center + t - estimated[name].center) / s)
            / extent,
        )
        for name, true in truth.items()
    }


COLMAP3_TABLES = {"cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries"}


def database_tables(path: Path) -> dict[str, list[str]]:
    """``{table: column names}`` of an SQLite file (SQLite's own bookkeeping left out)."""
    with contextlib.closing(sqlite3.connect(path)) as con:
        names = [n for (n,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {
            name: [row[1] for row in con.execute(f"PRAGMA table_info({name})")]
            for name in names
            if name != "sqlite_sequence"
        }


def has_only_colmap3_tables(path: Path) -> bool:
    """COLMAP 3.x's tables (and gift's provenance) and nothing pycolmap 4.x adds to them."""
    tables = database_tables(path)
    tables.pop("gift_attributes", None)
    return (
        set(tables) == COLMAP3_TABLES
        and "type" not in tables["descriptors"]
        and "camera1" not in tables["two_view_geometries"]
    )


def h5_contents(path: Path) -> dict[str, tuple]:
    """Everything an HDF5 file holds, comparable with ``==``: ``{object path: (kind,
    attributes, dtype, shape, bytes)}`` (datasets' dtype, shape and bytes; None for groups)."""

    def plain(attrs) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in attrs.items()}

    with h5py.File(path, "r") as f:
        contents = {"/": ("group", plain(f.attrs), None, None, None)}

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset):
                data = obj[()]
                contents[name] = (
                    "dataset",
                    plain(obj.attrs),
                    data.dtype.str,
                    data.shape,
                    data.tobytes(),
                )
            else:
                contents[name] = ("group", plain(obj.attrs), None, None, None)

        f.visititems(visit)
    return contents


def write_image(path: Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) RGB uint8 image (format from the suffix), creating folders."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cv2 could not write {path}")
    return path


def png_header(width: int, height: int) -> bytes:
    """A valid PNG (signature, IHDR, one tiny IDAT, IEND) that claims ``width x height``:
    a decompression bomb as far as any header-trusting reader goes."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return len(data).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    idat = zlib.compress(b"\0" * 4096, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def write_bad_images(folder: Path) -> dict[str, str]:
    """Write one file of each kind of bad input into ``folder``.

    Returns:
        ``{name: what the error message must say}``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    image = make_texture(48, 64, seed=9)
    jpg, png = (cv2.imencode(ext, image)[1].tobytes() for ext in (".jpg", ".png"))
    files = {
        "truncated.jpg": (jpg[: len(jpg) // 2], "truncated JPEG"),
        "truncated.png": (png[: len(png) // 2], "not a readable image"),
        "notes.png": (b"these are not pixels\n", "not a readable image"),
        "empty.jpg": (b"", "not a readable image"),
        "bomb.png": (png_header(100_000, 100_000), "100000x100000 pixels exceeds"),
    }
    for name, (data, _) in files.items():
        (folder / name).write_bytes(data)
    return {name: message for name, (_, message) in files.items()}


@pytest.fixture(scope="session")
def random_weights_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A weights folder with seeded random models of every architecture in its manifest,
    and XFeat's published weights (gift-xf's backbone, the xfeat peer) linked in."""
    directory = tmp_path_factory.mktemp("weights")
    for i, name in enumerate(TRAINABLE):
        torch.manual_seed(i)
        register_weights(
            name,
            build_model(architecture(name)),
            directory / f"{name}.pt",
            {"note": "seeded random weights for tests"},
        )
    entry = read_manifest(SHIPPED_WEIGHTS)[XFEAT]
    (directory / entry["file"]).symlink_to(entry_file(entry, SHIPPED_WEIGHTS))
    manifest = {**read_manifest(directory), XFEAT: entry}
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return directory


@pytest.fixture
def weights_env(monkeypatch, random_weights_dir) -> dict[str, str]:
    """Seeded random weights for in-process runs; the same environment for subprocesses."""
    monkeypatch.setenv(WEIGHTS_ENV, str(random_weights_dir))
    return {**os.environ, WEIGHTS_ENV: str(random_weights_dir)}


@pytest.fixture
def texture() -> np.ndarray:
    return make_texture()


@pytest.fixture(scope="session")
def posed_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A posed sequence: 5 rendered 320x240 views of textured planes (``images/*.png``)
    with their exact cameras as a COLMAP text model (``sparse/``)."""
    from giftcli.evaluation.ground_truth import write_colmap_model
    from giftcli.evaluation.plane_scenes import orbit_cameras, render_view, room_corner_quads

    root = tmp_path_factory.mktemp("scene") / "planes"
    (root / "images").mkdir(parents=True)
    quads = room_corner_quads([make_texture(240, 320, seed) for seed in (11, 12, 13, 14)])
    cameras = orbit_cameras(5, 320, 240, 260.0, max_roll_deg=15.0)
    for camera in cameras:
        view = cv2.cvtColor(render_view(quads, camera), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(root / "images" / camera.name), view)
    write_colmap_model(root / "sparse", cameras)
    return root


def sift_features_and_matches(image_dir: Path, out: Path, max_keypoints: int):
    """``(features.h5, matches.h5)`` in ``out``: DoG+SIFT features of ``image_dir`` and
    exhaustive mutual-NN matches, through the pipeline's own steps."""
    from giftcli import ExtractSettings, extract, match

    settings = ExtractSettings("sift", max_keypoints=max_keypoints, resize_max=0)
    features = extract(image_dir, out / "features.h5", settings).output
    return features, match(features, out / "matches.h5").output


@pytest.fixture(scope="session")
def scene_matches(posed_scene: Path, tmp_path_factory: pytest.TempPathFactory):
    """``(features.h5, matches.h5)``: DoG+SIFT features and exhaustive mutual-NN matches
    of :func:`posed_scene` (read-only for tests: copy before modifying)."""
    out = tmp_path_factory.mktemp("scene_matches")
    return sift_features_and_matches(posed_scene / "images", out, 800)
