"""``gift reconstruct``: COLMAP incremental mapping (pycolmap) from a database.

The mapper writes its models into a temporary folder next to the output; the model
with the most registered images is moved into place when mapping is over, so the
output folder is either absent, the previous one, or a complete model. One run at a
time writes an output (:class:`giftcli.runtime.output_lock.OutputLock`); the temporary folders of
killed runs are removed by the next one.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from ..io.colmap.database import open_database
from ..io.colmap.schema import schema_kept
from ..runtime.atomic import prepare_output, remove_stale_temporaries, temporary_path
from ..runtime.errors import GiftError
from ..runtime.output_lock import OutputLock

logger = logging.getLogger("giftcli")


class ReconstructionError(GiftError, RuntimeError):
    """Mapping that cannot start or produced no model; the message says why."""


@dataclass
class ReconstructionReport:
    """The written model, in numbers."""

    output: Path
    num_images: int
    num_registered: int
    num_points3D: int
    mean_reprojection_error: float
    num_models: int
    unregistered: list[str] = field(default_factory=list)


def reconstruct(
    database: Path,
    image_dir: Path,
    output: Path,
    num_threads: int = -1,
    min_model_size: int = 3,
    refine_intrinsics: bool = True,
    text: bool = False,
    overwrite: bool = False,
    random_seed: int = 0,
) -> ReconstructionReport:
    """Run incremental mapping on a verified database and write the largest model.

    Args:
        database: a COLMAP database with keypoints and verified two-view geometries
            (schema 3 or 4, which it keeps).
        image_dir: the images (only read for point colours; may lack some).
        output: folder for the model (``cameras``, ``images``, ``points3D``, ``rigs``,
            ``frames``; ``.bin``, or ``.txt`` with ``text``).
        num_threads: mapper threads (-1: all cores).
        min_model_size: fewest registered images for a model to be kept.
        refine_intrinsics: let bundle adjustment refine focal length and distortion.
        overwrite: replace an existing ``output``.
        random_seed: seed of COLMAP's RANSAC (same input, same model).

    Raises:
        ColmapError: ``database`` is missing or not a database.
        ReconstructionError: no verified pairs, an existing output, or no model.
        OutputBusyError: another process is writing ``output``.
    """
    import pycolmap

    database, output = Path(database), Path(output)
    prepare_output(output)
    with OutputLock(output), schema_kept(database):  # a schema-3 database keeps its tables
        if output.exists() and any(output.iterdir()) and not overwrite:
            raise ReconstructionError(f"{output}: exists and is not empty; pass --overwrite")
        with open_database(database) as db:
            num_images = db.num_images()
            num_verified = db.num_verified_image_pairs()
            names = {image.image_id: image.name for image in db.read_all_images()}
        if num_verified == 0:
            raise ReconstructionError(
                f"{database}: no verified image pairs (import matches with `gift import-colmap` "
                "or `gift match --database` first)"
            )
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        options.min_model_size = min_model_size
        options.random_seed = random_seed
        options.ba_refine_focal_length = refine_intrinsics
        options.ba_refine_extra_params = refine_intrinsics

        remove_stale_temporaries(output)  # those of killed runs, and a failed one of ours
        work = temporary_path(output)
        work.mkdir()
        try:
            models = pycolmap.incremental_mapping(str(database), str(image_dir), str(work), options)
            if not models:
                raise ReconstructionError(
                    f"{database}: the mapper found no model of >= {min_model_size} images "
                    f"({num_verified} verified pairs); try more matches or pairs"
                )
            best = max(models, key=lambda k: models[k].num_reg_images())
            rec = models[best]
            final = work / "model"
            final.mkdir()
            (rec.write_text if text else rec.write_binary)(str(final))
            if output.exists():
                shutil.rmtree(output)
            os.replace(final, output)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    registered = {image.name for image in rec.images.values() if image.has_pose}
    report = ReconstructionReport(
        output=output,
        num_images=num_images,
        num_registered=len(registered),
        num_points3D=rec.num_points3D(),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
        num_models=len(models),
        unregistered=sorted(set(names.values()) - registered),
    )
    if len(models) > 1:
        logger.warning("the mapper made %d models; kept the largest", len(models))
    return report
