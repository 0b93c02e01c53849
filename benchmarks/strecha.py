"""Real photographs (``make bench STRECHA=PATH``): the Strecha MVS sequences with their
ground-truth cameras, the GIFT paper's Table 6 and more.

For every descriptor (``--descriptors``), at the same extraction settings, on each sequence
(an entry ``NAME@R`` is descriptor NAME matched with Lowe's ratio test at R, as hloc's
``NN-ratio`` and COLMAP match SIFT; the others by mutual nearest neighbours alone, as
``gift match`` does by default):

- relative pose (``gift pose-eval``'s code, poselib at 1 px of the image as described:
  4.8 px of a 3072 px image described at 640 px): the paper's Table 6 (mean and
  median rotation error over consecutive pairs, the paper's figures beside ours), and pose
  AUC@5/10/20 over all pairs and over neighbour pairs (``|i - j| <= 2``);
- the same on the neighbour pairs with their second image rolled about its principal point
  by an angle drawn uniformly over the full circle (:mod:`giftcli.evaluation.rolled_views`,
  seeded): the real-photo counterpart of an in-plane turn, where an upright descriptor must
  fail (the wider pairs, which fail for every descriptor upright, would cost the most
  RANSAC time and add nothing);
- a reconstruction with the pipeline's own steps (exhaustive pairs, mutual NN,
  ``import-colmap``, ``reconstruct``): registered images, 3D points, mean track length,
  reprojection error, and the cameras' median centre (m) and rotation (deg) errors against the
  ground truth after a similarity alignment (:mod:`giftcli.evaluation.model_alignment`);
- COLMAP's own SIFT pipeline (Debian's ``colmap`` 3.8, its defaults: ``feature_extractor``,
  ``exhaustive_matcher``, ``mapper``, on CPU) as the row a COLMAP user compares with.

Settings are chosen on fountain-P11 and Herz-Jesus-P8/P25 (:data:`CHOICE`); entry-P10 and
castle-P19/P30 (:data:`TEST`) are test figures. A failed pair counts as 180 degrees.
Writes ``RESULTS/strecha.md`` and ``RESULTS/strecha.json``; a rerun reuses the features,
matches and models it finds.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import json
import math
import os
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import click
import numpy as np

from giftcli.cli.network_options import precision_option
from giftcli.cli.options import colmap_logging, device_option, weights_option
from giftcli.cli.policy import fail, setup_logging
from giftcli.evaluation.ground_truth import (
    GroundTruthError,
    PosedImage,
    load_ground_truth,
    read_colmap_model,
)
from giftcli.evaluation.model_alignment import camera_errors
from giftcli.evaluation.pose_eval import PoseEvalConfig, evaluate_poses
from giftcli.evaluation.pose_metrics import PairResult, pose_auc
from giftcli.evaluation.rolled_views import rolled_name, write_rolled_sequence
from giftcli.features.descriptors import load_descriptor
from giftcli.features.presets import DEFAULT_SETTINGS, ExtractSettings
from giftcli.io.features_file import H5FeatureSink, read_features
from giftcli.io.h5_reading import read_attrs
from giftcli.io.images import ImageError
from giftcli.matching.mutual_nn import MatchConfig
from giftcli.matching.pairs import write_pairs
from giftcli.runtime.atomic import atomic_write_text
from giftcli.sfm.colmap_import import import_colmap
from giftcli.sfm.reconstruction import ReconstructionError, reconstruct
from giftcli.sfm.relative_pose import DEFAULT_THRESHOLD_PX

CHOICE = ("fountain-P11", "Herz-Jesus-P8", "Herz-Jesus-P25")
TEST = ("entry-P10", "castle-P19", "castle-P30")
SEQUENCES = CHOICE + TEST
DESCRIPTORS = (
    "sift",
    "sift@0.8",
    "xfeat",
    "gift-dw",
    "gift",
    "gift-xf-lite",
    "gift-xf-fast",
    "gift-xf",
    "gift-xf-s",
)
NEIGHBOURS = 2

PAPER_TABLE6 = {
    "Herz-Jesus-P8": (0.656, 0.582, 0.662),
    "Herz-Jesus-P25": (4.968, 2.756, 5.296),
    "fountain-P11": (0.821, 1.268, 0.587),
    "entry-P10": (1.368, 1.259, 3.844),
    "castle-P30": (3.431, 1.741, 2.706),
    "castle-P19": (1.887, 1.991, 3.018),
}
"""The paper's Table 6, DoG columns: mean rotation error (deg) of GIFT, GIFT-F (fine-tuned
on GL3D) and SIFT on consecutive pairs (its own pipeline: OpenCV RANSAC, full-size images)."""

GET_DATA = (
    "the Strecha MVS sequences are the folder Benchmarking_Camera_Calibration_2008 of the "
    "public repository openMVG/SfM_quality_evaluation on GitHub (about 300 MB): clone it and "
    "pass that folder, e.g. `make bench STRECHA=SfM_quality_evaluation/"
    "Benchmarking_Camera_Calibration_2008`"
)


def sequence_folders(data: Path, names: list[str]) -> dict[str, Path]:
    """The sequences ``names`` of the release folder ``data``."""
    if not data.is_dir():
        fail(f"{data}: not a directory; {GET_DATA}")
    missing = [n for n in names if not (data / n / "images").is_dir()]
    if missing:
        fail(f"{data}: no sequence {', '.join(missing)}; {GET_DATA}")
    return {n: data / n for n in names}


def positions(names: list[str]) -> dict[str, int]:
    """Each image's place in the sequence ``names`` (in order); a rolled copy stands
    where its image does. Two images are ``abs(difference)`` apart."""
    return {
        **{n: i for i, n in enumerate(names)},
        **{rolled_name(n): i for i, n in enumerate(names)},
    }


def pair_figures(results: list[PairResult], names: list[str]) -> dict:
    """Per pair: how far apart its images are in the sequence (:func:`positions`), its
    rotation and pose errors (deg); failures."""
    position = positions(names)
    return {
        "gap": [abs(position[r.name1] - position[r.name0]) for r in results],
        "err_R": [r.err_R_deg for r in results],
        "pose_error": [r.pose_error_deg for r in results],
        "failed": sum(not r.success for r in results),
    }


def pooled(rows: dict[str, dict], part: str, sequences: list[str]) -> dict:
    """Over the pairs of ``sequences`` together: AUC@5/10/20 of all and of neighbour pairs
    (``|i - j| <= NEIGHBOURS``), failures."""
    gap = np.concatenate([rows[s][part]["gap"] for s in sequences])
    error = np.concatenate([rows[s][part]["pose_error"] for s in sequences])
    return {
        "pairs": int(len(gap)),
        "auc_all": pose_auc(error),
        "auc_neighbours": pose_auc(error[gap <= NEIGHBOURS]),
        "failed": int(sum(rows[s][part]["failed"] for s in sequences)),
    }


def consecutive_errors(rows: dict[str, dict], sequence: str) -> np.ndarray:
    """Table 6's rotation errors: the upright pairs of consecutive images."""
    part = rows[sequence]["upright"]
    return np.array(part["err_R"])[np.array(part["gap"]) == 1]


def subset_features(source: Path, target: Path, names: list[str]) -> None:
    """``target``: the images ``names`` of the features file ``source``, same attributes."""
    sink = H5FeatureSink(target, read_attrs(source), overwrite=True)
    for name in names:
        sink.put(name, read_features(source, name))
    sink.close()


def model_figures(model_dir: Path, truth: dict[str, PosedImage]) -> dict:
    """A COLMAP model's size and its cameras against the ground truth."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    errors = camera_errors(read_colmap_model(model_dir), truth)
    return {
        "images": len(truth),
        "registered": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "track_length": float(rec.compute_mean_track_length()),
        "reprojection_px": float(rec.compute_mean_reprojection_error()),
        "centre_error_m": errors.median_centre_error,
        "rotation_error_deg": errors.median_rotation_error_deg,
    }


def no_model(truth: dict[str, PosedImage], why: str) -> dict:
    return {"images": len(truth), "registered": 0, "points3D": 0, "failed": why}


def evaluate_descriptor(
    sequence: Path,
    rolled: Path,
    pairs: dict[str, Path],
    work: Path,
    config: PoseEvalConfig,
    identity: dict,
    with_rolled: bool = True,
) -> dict:
    """Upright (and rolled) poses and a reconstruction of one sequence with one descriptor
    (``identity``: :func:`descriptor_identity`).

    The upright run extracts every image of ``rolled`` (the sequence and its rolled
    copies) once; the rolled run and the reconstruction reuse its features. The figures
    are kept in ``work/figures.json`` and reused by a run with the same settings and the
    same descriptor; with others, the work folder is made anew.
    """
    settings = {
        "descriptor": identity,
        "extraction": vars(config.extraction),
        "estimator": config.estimator,
        "threshold_px": config.threshold_px,
        "matcher": json.loads(config.matcher.to_json()),
        "rolled": str(rolled),
        "rolled_pairs": f"|i - j| <= {NEIGHBOURS}",
    }
    cache = work / "figures.json"
    if cache.is_file():
        kept = json.loads(cache.read_text())
        if kept["settings"] == settings and ("rolled" in kept["figures"] or not with_rolled):
            return kept["figures"]
        if kept["settings"] != settings:  # features of another descriptor: none reused
            shutil.rmtree(work)
    image_dir, truth = load_ground_truth(sequence)
    upright = evaluate_poses(rolled, work / "upright", replace(config, pairs=pairs["upright"]))
    figures = {"upright": pair_figures(upright.results, sorted(truth))}
    features = work / "upright" / f"features-{config.extraction.descriptor}.h5"
    if with_rolled:
        turned = evaluate_poses(
            rolled, work / "rolled", replace(config, pairs=pairs["rolled"]), features=features
        )
        figures["rolled"] = pair_figures(turned.results, sorted(truth))
    recon = work / "reconstruction"
    model = recon / "model"
    if not (model / "images.bin").is_file():
        subset_features(features, recon / "features.h5", sorted(truth))
        matches = work / "upright" / f"matches-{config.extraction.descriptor}.h5"
        import_colmap(
            recon / "features.h5",
            matches,
            recon / "database.db",
            image_dir,
            pairs=pairs["upright"],
            overwrite=True,
        )
        try:
            reconstruct(recon / "database.db", image_dir, model, overwrite=True)
        except ReconstructionError as e:
            figures["reconstruction"] = no_model(truth, str(e))
    if "reconstruction" not in figures:
        figures["reconstruction"] = model_figures(model, truth)
    atomic_write_text(cache, json.dumps({"settings": settings, "figures": figures}) + "\n")
    return figures


def parse_entry(entry: str) -> tuple[str, float | None]:
    """A ``--descriptors`` entry, ``NAME`` or ``NAME@R``, as (descriptor, Lowe ratio or None).

    Raises:
        click.BadParameter: a ratio that is not a number in (0, 1].
    """
    name, _, ratio = entry.partition("@")
    if not ratio:
        return name, None
    try:
        value = float(ratio)
    except ValueError:
        value = math.nan
    if not 0 < value <= 1:
        raise click.BadParameter(f"{entry!r}: the ratio after @ must be in (0, 1]")
    return name, value


def descriptor_identity(name: str, weights: Path | None) -> dict:
    """What makes a descriptor's features what they are: its weights' sha256 and, for a
    learned one, its model's settings (shares and readings included)."""
    descriptor = load_descriptor(name, "cpu", weights, "fp32")
    model = getattr(descriptor, "model", None)
    return {"sha256": descriptor.sha256, "settings": model.settings.to_dict() if model else None}


def colmap_sift(sequence: Path, work: Path) -> dict:
    """COLMAP's own SIFT pipeline with its defaults (CPU); the largest model it made."""
    _, truth = load_ground_truth(sequence)
    sparse = work / "sparse"
    if not (work / "done").is_file():
        if shutil.which("colmap") is None:
            return no_model(truth, "no `colmap` on PATH (`make colmap` installs Debian's)")
        shutil.rmtree(work, ignore_errors=True)
        sparse.mkdir(parents=True)
        database, images = str(work / "database.db"), str(sequence / "images")
        env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
        start = time.perf_counter()
        for command in (
            ["feature_extractor", "--database_path", database, "--image_path", images,
             "--SiftExtraction.use_gpu", "0"],
            ["exhaustive_matcher", "--database_path", database, "--SiftMatching.use_gpu", "0"],
            ["mapper", "--database_path", database, "--image_path", images,
             "--output_path", str(sparse)],
        ):  # fmt: skip
            with open(work / "log.txt", "a") as log:
                subprocess.run(["colmap", *command], check=True, env=env, stdout=log, stderr=log)
        atomic_write_text(work / "done", f"{time.perf_counter() - start:.0f}\n")
    models = [d for d in sparse.iterdir() if (d / "images.bin").is_file()]
    if not models:
        return no_model(truth, "the mapper made no model")
    import pycolmap

    best = max(models, key=lambda d: pycolmap.Reconstruction(str(d)).num_reg_images())
    return {**model_figures(best, truth), "seconds": float((work / "done").read_text())}


def percent(values: list[float]) -> str:
    return " / ".join("-" if math.isnan(v) else f"{100 * v:.1f}" for v in values)


def table6(table: dict[str, dict], sequences: list[str]) -> list[str]:
    labels = [label for label in table if label != "colmap-sift"]
    out = [
        "| sequence | " + " | ".join(labels) + " | paper: GIFT | GIFT-F | SIFT |",
        "|---|" + "---:|" * (len(labels) + 3),
    ]
    for s in sequences:
        cells = [consecutive_errors(table[label], s) for label in labels]
        row = [f"{c.mean():.3f} ({np.median(c):.3f})" for c in cells]
        row += [f"{v:.3f}" for v in PAPER_TABLE6[s]]
        out.append(f"| {s} | " + " | ".join(row) + " |")
    means = [np.mean([consecutive_errors(table[lb], s).mean() for s in sequences]) for lb in labels]
    paper = [np.mean([PAPER_TABLE6[s][i] for s in sequences]) for i in range(3)]
    out.append("| average | " + " | ".join(f"{v:.3f}" for v in [*means, *paper]) + " |")
    return out


def auc_table(table: dict[str, dict], sequences: list[str]) -> list[str]:
    choice = [s for s in sequences if s in CHOICE]
    test = [s for s in sequences if s in TEST]
    out = [
        "| descriptor | all pairs | neighbour pairs | rolled neighbour pairs "
        "| all pairs, choice / test sequences (AUC@5) | failed (upright / rolled) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for label, rows in table.items():
        if label == "colmap-sift":
            continue
        up = pooled(rows, "upright", sequences)
        have_rolled = all("rolled" in rows[s] for s in sequences)
        turned = pooled(rows, "rolled", sequences) if have_rolled else None
        split = [
            percent(pooled(rows, "upright", g)["auc_all"][:1]) if g else "-" for g in (choice, test)
        ]
        cells = [
            percent(up["auc_all"]),
            percent(up["auc_neighbours"]),
            percent(turned["auc_all"]) if turned else "-",
            " / ".join(split),
            f"{up['failed']} / {turned['failed'] if turned else '-'}",
        ]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return out


def reconstruction_table(table: dict[str, dict], sequences: list[str]) -> list[str]:
    out = [
        "| descriptor | sequence | registered | 3D points | track length | reprojection (px) "
        "| centre error (m) | rotation error (deg) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for label, rows in table.items():
        for s in sequences:
            r = rows[s]["reconstruction"]
            if "failed" in r:
                out.append(f"| {label} | {s} | 0 / {r['images']} | - | - | - | - | - |")
                continue
            out.append(
                f"| {label} | {s} | {r['registered']} / {r['images']} | {r['points3D']} "
                f"| {r['track_length']:.2f} | {r['reprojection_px']:.2f} "
                f"| {r['centre_error_m']:.3f} | {r['rotation_error_deg']:.3f} |"
            )
        registered = sum(rows[s]["reconstruction"]["registered"] for s in sequences)
        images = sum(rows[s]["reconstruction"]["images"] for s in sequences)
        points = sum(rows[s]["reconstruction"]["points3D"] for s in sequences)
        out.append(f"| {label} | all | {registered} / {images} | {points} | | | | |")
    return out


def write_report(
    results: Path, table: dict[str, dict], sequences: list[str], settings: ExtractSettings
) -> str:
    """``strecha.md`` and ``strecha.json`` in ``results``; returns the Markdown."""
    choice = ", ".join(s for s in sequences if s in CHOICE) or "none"
    test = ", ".join(s for s in sequences if s in TEST) or "none"
    size = f"{settings.resize_max} px" if settings.resize_max else "full size"
    lines = [
        f"Strecha MVS: {settings.detector} keypoints (at most {settings.max_keypoints}) on "
        f"images at {size}, mutual NN (NAME@R: with Lowe's ratio R), poselib at "
        f"{DEFAULT_THRESHOLD_PX:g} px of the images as described; a failed pair counts as 180 deg. "
        f"Choice sequences: {choice}; test sequences: {test}.\n",
        "## Table 6: mean rotation error on consecutive pairs (deg, median in brackets)\n",
        *table6(table, sequences),
        "\n## Pose AUC@5 / 10 / 20 (%), the pairs of every sequence together\n",
        *auc_table(table, sequences),
        "\n## Reconstructions (exhaustive pairs; COLMAP's own SIFT pipeline as colmap-sift)\n",
        *reconstruction_table(table, sequences),
    ]
    text = "\n".join(lines) + "\n"
    atomic_write_text(results / "strecha.md", text)
    doc = {"settings": vars(settings), "sequences": sequences, "table": table}
    atomic_write_text(results / "strecha.json", json.dumps(doc) + "\n")
    return text


@click.command()
@click.option(
    "--data",
    type=click.Path(path_type=Path),
    required=True,
    help="the release's Benchmarking_Camera_Calibration_2008 folder (how to get it: --help)",
)
@click.option(
    "--results",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path(__file__).resolve().parents[1] / "results" / "strecha",
    show_default=True,
)
@click.option("--descriptors", default=",".join(DESCRIPTORS), show_default=True)
@click.option("--sequences", default=",".join(SEQUENCES), show_default=True)
@click.option("--resize-max", type=int, default=DEFAULT_SETTINGS.resize_max, show_default=True)
@click.option(
    "--max-keypoints", type=int, default=DEFAULT_SETTINGS.max_keypoints, show_default=True
)
@click.option("--seed", type=int, default=0, show_default=True, help="of the roll angles")
@click.option("--colmap/--no-colmap", default=True, show_default=True, help="COLMAP's SIFT row")
@click.option(
    "--rolled/--no-rolled",
    "with_rolled",
    default=True,
    show_default=True,
    help="the rolled pairs too (reused where an earlier run made them)",
)
@weights_option
@device_option
@precision_option
@click.option("-q", "--quiet", is_flag=True, help="no progress messages")
def main(
    data: Path,
    results: Path,
    descriptors: str,
    sequences: str,
    resize_max: int,
    max_keypoints: int,
    seed: int,
    colmap: bool,
    with_rolled: bool,
    weights: Path | None,
    device: str,
    precision: str,
    quiet: bool,
) -> None:
    """The Strecha MVS benchmark (module doc). Data: the Benchmarking_Camera_Calibration_2008
    folder of the public repository openMVG/SfM_quality_evaluation on GitHub."""
    setup_logging(quiet)
    colmap_logging(quiet)
    start = time.perf_counter()
    names = [s.strip() for s in sequences.split(",")]
    unknown = sorted(set(names) - set(SEQUENCES))
    if unknown:
        fail(f"--sequences: unknown {', '.join(unknown)}; choose from {', '.join(SEQUENCES)}")
    # parsed before any work, so that a bad ratio fails at once
    entries = {entry: parse_entry(entry) for entry in (d.strip() for d in descriptors.split(","))}
    folders = sequence_folders(data, names)
    table: dict[str, dict] = {}
    try:
        prepared = {}
        for name, folder in folders.items():
            rolled = results / f"rolled-seed{seed}" / name
            upright_pairs, rolled_pairs = write_rolled_sequence(folder, rolled, seed)
            place = positions(sorted({n for p in upright_pairs for n in p}))
            rolled_pairs = [
                (a, b) for a, b in rolled_pairs if abs(place[a] - place[b]) <= NEIGHBOURS
            ]
            prepared[name] = (rolled, {"upright": rolled / "pairs-upright.txt",
                                       "rolled": rolled / "pairs-rolled.txt"})  # fmt: skip
            write_pairs(prepared[name][1]["upright"], upright_pairs)
            write_pairs(prepared[name][1]["rolled"], rolled_pairs)
        for entry, (descriptor, ratio) in entries.items():
            settings = ExtractSettings(descriptor, "dog", max_keypoints, resize_max=resize_max)
            config = PoseEvalConfig(
                matcher=MatchConfig(ratio=ratio),
                extraction=settings,
                weights=weights,
                device=device,
                precision=precision,
            )
            identity = descriptor_identity(descriptor, weights)
            for name, folder in folders.items():
                if not quiet:
                    click.echo(f"strecha: {entry}: {name}", err=True)
                rolled, pairs = prepared[name]
                work = results / f"{entry}-{resize_max}px-{max_keypoints}" / name
                table.setdefault(entry, {})[name] = evaluate_descriptor(
                    folder, rolled, pairs, work, config, identity, with_rolled
                )
        if colmap:
            for name, folder in folders.items():
                if not quiet:
                    click.echo(f"strecha: COLMAP's SIFT: {name}", err=True)
                model = colmap_sift(folder, results / "colmap-sift" / name)
                table.setdefault("colmap-sift", {})[name] = {"reconstruction": model}
    except (GroundTruthError, ImageError, ValueError, subprocess.CalledProcessError) as e:
        fail(str(e))
    text = write_report(
        results, table, names, ExtractSettings("*", "dog", max_keypoints, resize_max=resize_max)
    )
    click.echo(text)
    click.echo(f"strecha.py: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
