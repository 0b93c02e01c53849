"""COLMAP cameras for gift's images, as COLMAP's own importer makes them: from the image
size and EXIF focal length, one shared camera, or known intrinsics from a file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..text_lists import read_lines
from .schema import ColmapError

DEFAULT_CAMERA_MODEL = "SIMPLE_RADIAL"
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
"""The models a camera made from an image size can have (``--camera-model``)."""
DEFAULT_FOCAL_FACTOR = 1.2
"""COLMAP's default focal length, in units of the longer image side, without EXIF."""


@dataclass(frozen=True)
class CameraOptions:
    """How the cameras of new images are made (``--camera-model``, ``--single-camera``,
    ``--intrinsics``): from each image's size and EXIF in ``model``, one shared by all
    images, and known cameras by image name that override both."""

    model: str = DEFAULT_CAMERA_MODEL
    single: bool = False
    intrinsics: Path | None = None

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ColmapError(
                f"unknown camera model {self.model!r}; choose from {list(CAMERA_MODELS)}"
            )


def camera_from_image_size(
    width: int, height: int, model: str = DEFAULT_CAMERA_MODEL, image_path: Path | None = None
):
    """A COLMAP camera for an image of ``width`` x ``height`` px, as COLMAP's importer
    makes it: the EXIF focal length of ``image_path`` when it has one (then marked as a
    prior), else ``1.2 * max(width, height)``; principal point at the image centre.
    """
    import pycolmap

    if model not in CAMERA_MODELS:
        raise ColmapError(f"unknown camera model {model!r}; choose from {list(CAMERA_MODELS)}")
    focal = None
    if image_path is not None and Path(image_path).is_file():
        bitmap = pycolmap.Bitmap.read(str(image_path), False)
        focal = bitmap.exif_focal_length() if bitmap is not None else None
    camera = pycolmap.Camera.create_from_model_name(
        1, model, focal or DEFAULT_FOCAL_FACTOR * max(width, height), int(width), int(height)
    )
    camera.has_prior_focal_length = focal is not None
    return camera


def read_intrinsics(path: Path) -> dict:
    """Known cameras from a text file in hloc's query-list format, by image name::

        <image name> <COLMAP model> <width> <height> <params...>

    ``#`` lines are comments. Each camera is marked as having a known focal length.

    Raises:
        ColmapError: not text, or a malformed line (file and line number in the message).
    """
    import pycolmap

    path = Path(path)
    cameras = {}
    for number, line in read_lines(path, "intrinsics file", ColmapError):
        fields = line.split()
        where = f"{path}:{number}"
        if len(fields) < 5:
            raise ColmapError(f"{where}: expected 'name MODEL WIDTH HEIGHT PARAMS...'")
        name, model = fields[0], fields[1]
        try:
            width, height = int(fields[2]), int(fields[3])
            params = [float(v) for v in fields[4:]]
        except ValueError as e:
            raise ColmapError(f"{where}: {e}") from e
        if model not in pycolmap.CameraModelId.__members__ or model == "INVALID":
            raise ColmapError(f"{where}: unknown camera model {model!r}")
        camera = pycolmap.Camera.create_from_model_name(1, model, 1.0, width, height)
        if len(params) != len(camera.params):
            raise ColmapError(
                f"{where}: {model} takes {len(camera.params)} parameters, got {len(params)}"
            )
        camera.params = params
        camera.has_prior_focal_length = True
        if name in cameras:
            raise ColmapError(f"{where}: image {name!r} listed twice")
        cameras[name] = camera
    return cameras


def known_camera(known: dict, name: str, size: tuple[int, int], intrinsics: Path, seen: str):
    """The camera that ``intrinsics`` lists for image ``name`` (None where it lists none).

    Raises:
        ColmapError: its size is not the image's ``size`` (``seen`` says where that size
            was read, for the message).
    """
    camera = known.get(name)
    if camera is not None and (camera.width, camera.height) != tuple(size):
        raise ColmapError(
            f"{intrinsics}: {name} is {camera.width}x{camera.height} there, but {seen}"
        )
    return camera


def cameras_for(
    features: Path,
    sizes: dict[str, tuple[int, int]],
    image_dir: Path | None,
    options: CameraOptions,
) -> dict:
    """``{name: camera}``; images sharing one camera object share one database camera."""
    intrinsics, camera_model = options.intrinsics, options.model
    known = read_intrinsics(intrinsics) if intrinsics is not None else {}
    unknown = sorted(set(known) - set(sizes))
    if unknown:
        raise ColmapError(f"{intrinsics}: images not in {features}: {', '.join(unknown[:10])}")
    for name in known:
        w, h = sizes[name]
        known_camera(known, name, (w, h), intrinsics, f"{w}x{h} in {features}")
    if options.single:
        distinct = sorted({f"{w}x{h}" for w, h in sizes.values()})
        if len(distinct) > 1:
            raise ColmapError(
                f"{features}: --single-camera needs one image size, found {', '.join(distinct)}"
            )
        listed = {(c.model_name, tuple(c.params)) for c in known.values()}
        if len(listed) > 1:
            raise ColmapError(f"{intrinsics}: --single-camera, but it lists different cameras")
        first = next(iter(sorted(sizes)))
        camera = next(iter(known.values()), None) or camera_from_image_size(
            *sizes[first], camera_model, image_dir / first if image_dir else None
        )
        return dict.fromkeys(sizes, camera)
    return {
        name: known.get(name)
        or camera_from_image_size(w, h, camera_model, image_dir / name if image_dir else None)
        for name, (w, h) in sizes.items()
    }
