"""Speed of GIFT on one 480x360 image with 1024 keypoints, next to its references.

Run by ``make bench`` (``python benchmarks/speed.py``). In one run, medians over
``--repeats`` runs of: the 25 group warps, the vanilla CNN over them (sampled at the
keypoints) in fp32 and bf16, the same network run the authors' way (25 batch-1 passes
of plain PyTorch modules: ``nn.InstanceNorm2d``, default NCHW layout), the group CNN,
the whole describe step of gift (fp32, bf16) and of gift-dw (detector windows: 11 half-octave
scales x 8 rotations; fp32, bf16), each fp32 one also with its passes in order instead of side
by side in threads (giftcli/runtime/thread_jobs.py) and with PyTorch's InstanceNorm ops
instead of the fused native kernel (giftcli/model/fused_norm.py), gift-xf (the same group on
XFeat's backbone, and its upright counterpart gift-xf-s), XFeat alone (its descriptors at the
keypoints, and its own detect + describe), OpenCV SIFT, and the machine's
float32 matmul rate. gift-xf, gift-xf-s, gift-xf-fast (gift-xf's patch and group centre on
4 quarter turns, no group CNNs) and gift-xf-lite (gift-xf-fast on 32 px patches) are also
profiled stage by stage (the stages of their describe step, each timed and its FLOPs
counted, their rate set against the matmul rate).
The default's describe is set against SIFT's detect + describe, and timed in turn with it
round by round (in bf16 too where the CPU has bf16 units) before anything else runs: in
one process the default's describe is about 30 % slower against SIFT once the other
models have run (campaign/EXPERIMENTS.md), and a `gift extract` process runs one model.
Their time over gift-dw's is timed apart, the describes in turn round by round (a single
row drifts over a run on a shared machine). The CNN's FLOPs are counted from its layer
shapes. gift and gift-dw have seeded random weights, the XFeat-based ones the shipped
weights: speed does not depend on them.
Then the folder throughput: whole ``gift extract`` processes (start-up included) over
``--folder-images`` 480x360 photos from data/ for the default descriptor, XFeat (at the
DoG keypoints and at its own) and SIFT.

Timings are wall-clock on a possibly shared machine: the load average is printed with
them. docs/performance.md records a run.
"""

from __future__ import annotations

from giftcli.runtime.cpu_defaults import apply_cpu_runtime_defaults

apply_cpu_runtime_defaults()  # before torch loads, as the `gift` command does

import argparse
import copy
import functools
import operator
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from giftcli.features.descriptors import XFeatDescriptor, model_descriptors
from giftcli.features.detectors import DoGDetector, XFeatDetector
from giftcli.features.presets import DEFAULT_SETTINGS
from giftcli.io.images import read_image, to_gray
from giftcli.model import fused_norm
from giftcli.model.descriptor_models import build_model
from giftcli.model.group_features import group_features_from_warps, sample_feature_map
from giftcli.model.group_sampling import GIFT_GRID, GroupWarps, warp_group
from giftcli.model.networks import InstanceNorm, VanillaCNN, l2_normalize, normalize_image
from giftcli.model.precision import cpu_has_native_bf16
from giftcli.model.registry import architecture
from giftcli.model.weights import load_model, load_xfeat_net
from giftcli.model.xfeat import XFEAT
from giftcli.runtime.thread_jobs import in_order

ROOT = Path(__file__).resolve().parents[1]
IMAGE = ROOT / "benchmarks" / "demo_scene" / "images" / "view00.jpg"
FOLDER_SOURCE = ROOT / "data" / "train_images.txt"
SIZE = (480, 360)
NUM_KEYPOINTS = 1024
GOAL = 0.75
"""The CNN stage should reach this fraction of the float32 matmul rate."""
CPU = torch.device("cpu")
ENV_KEYS = ("OMP_WAIT_POLICY", "THP_MEM_ALLOC_ENABLE", "OMP_NUM_THREADS")


def in_order_timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """:func:`timed` with describe's passes one after the other (no thread jobs)."""
    with in_order():
        return timed(fn, repeats)


def torch_norm_timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """:func:`timed` with PyTorch's InstanceNorm ops instead of the fused native kernel."""
    with fused_norm.disabled():
        return timed(fn, repeats)


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) wall time in seconds of ``fn()`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def interleaved_ratios(
    fns: dict[str, Callable[[], object]], base: str, rounds: int
) -> dict[str, tuple[float, float, float]]:
    """Median, min and max over ``rounds`` of each function's time divided by ``base``'s,
    all timed in turn within each round (after one warm-up call each), so that the
    machine's drift over a run cancels out of the ratio."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    ratios = {}
    for name in fns:
        per_round = [t / b for t, b in zip(times[name], times[base], strict=True)]
        ratios[name] = (statistics.median(per_round), min(per_round), max(per_round))
    return ratios


def cnn_flops(cnn: VanillaCNN, sizes: list[tuple[int, int]]) -> float:
    """Multiply-adds x 2 of the CNN's convolutions over images of the given (h, w)."""
    total = 0.0
    for h, w in sizes:
        for layer in cnn.layers:
            if isinstance(layer, nn.Conv2d):
                kh, kw = layer.kernel_size
                total += 2.0 * layer.in_channels * layer.out_channels * kh * kw * h * w
            elif isinstance(layer, nn.AvgPool2d):
                h, w = h // 2, w // 2
    return total


def reference_features(cnn: VanillaCNN, warps: GroupWarps) -> torch.Tensor:
    """The authors' way: each warp alone through plain PyTorch modules, NCHW."""
    plain = []
    for layer in cnn.layers:
        if isinstance(layer, nn.Conv2d):
            channels = layer.out_channels
        plain.append(nn.InstanceNorm2d(channels) if isinstance(layer, InstanceNorm) else layer)
    layers = nn.Sequential(*plain)
    feats = []
    for image, points in zip(warps.images, warps.points, strict=True):
        x = normalize_image(torch.from_numpy(image[None])).contiguous()
        fmap = l2_normalize(layers(x), dim=1)
        pts = torch.from_numpy(points[None]).float()
        feats.append(sample_feature_map(fmap, pts, cnn.stride)[0])
    return torch.stack(feats, dim=2)


def matmul_rates(repeats: int) -> dict[str, float]:
    """Best median float32 GFLOP/s of torch.matmul and numpy.matmul over a few sizes."""
    rates = {"torch": 0.0, "numpy": 0.0}
    for n in (2048, 4096):
        a, b = (torch.randn(n, n) for _ in range(2))
        for name, operands in (("torch", (a, b)), ("numpy", (a.numpy(), b.numpy()))):
            seconds = timed(functools.partial(operator.matmul, *operands), repeats)[0]
            rates[name] = max(rates[name], 2.0 * n**3 / seconds / 1e9)
    return rates


def stage_profile(model, image, keypoints, repeats: int) -> list[tuple[str, float, float]]:
    """A GIFT model's describe step stage by stage, as its ``forward`` runs them:
    ``(stage, median seconds, GFLOP)`` with the FLOPs counted by PyTorch's
    FlopCounterMode (the jobs run in order for it: it counts in its own thread)."""
    xy, sizes, angles = keypoints.xy, keypoints.sizes, keypoints.angles
    stages = {
        "group features (warps, backbone, windows)": lambda: model.window_features(
            image, xy, sizes, angles
        ),
    }
    if model.embedder is not None:
        gfeats = model.window_features(image, xy, sizes, angles)
        stages["group CNNs (embedder)"] = lambda: model.embedder(gfeats)
    if model.settings.patch is not None:
        stages["keypoint patches"] = lambda: model.patch_part(image, xy, sizes, angles)
    if model.settings.image_share:
        stages["whole image at the keypoints"] = lambda: model.image_part(image, xy)
    stages["describe, all of it"] = lambda: model_descriptors(model, image, keypoints)
    rows = []
    with torch.no_grad():
        for name, fn in stages.items():
            with in_order(), FlopCounterMode(display=False) as counter:
                fn()
            rows.append((name, timed(fn, repeats)[0], counter.get_total_flops() / 1e9))
    return rows


def cpu_description() -> str:
    """The CPU model and its bf16-relevant flags (from /proc/cpuinfo where there is one)."""
    model, flags = platform.processor() or platform.machine(), set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    wanted = ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    present = ", ".join(f for f in wanted if f in flags) or "none of " + ", ".join(wanted)
    return f"{model} ({present}; native bf16: {cpu_has_native_bf16()})"


def folder_photos(images: int) -> list[str]:
    """The first ``images`` training photos (``make data``), checked before any timing."""
    if not FOLDER_SOURCE.is_file():
        raise SystemExit(f"{FOLDER_SOURCE}: missing; run `make data` or give --folder-images 0")
    names = [n for n in FOLDER_SOURCE.read_text().split() if n][:images]
    if len(names) < images:
        raise SystemExit(f"{FOLDER_SOURCE}: {len(names)} images listed, {images} needed")
    return names


def folder_throughput(names: list[str], threads: int) -> dict[str, float]:
    """Images/s of whole ``gift extract`` processes over the photos resized to 480x360."""
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        folder.mkdir()
        for i, name in enumerate(names):
            photo = cv2.resize(read_image(ROOT / "data" / "wallpapers" / name), SIZE)
            cv2.imwrite(str(folder / f"{i:03d}.jpg"), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        for label, options in (
            (f"{DEFAULT_SETTINGS.descriptor} (the default)", []),
            ("xfeat, at the DoG keypoints", ["--descriptor", XFEAT]),
            ("xfeat, its own keypoints", ["--preset", f"{XFEAT}-{XFEAT}-4k"]),
            ("sift", ["--descriptor", "sift"]),
        ):
            out = Path(tmp) / f"{len(rates)}.h5"
            command = [sys.executable, "-m", "giftcli", "extract", str(folder), "-o", str(out)]
            start = time.perf_counter()
            subprocess.run(
                [*command, "--max-keypoints", str(NUM_KEYPOINTS), "-q", *options],
                check=True,
                env=env,
            )
            rates[label] = len(names) / (time.perf_counter() - start)
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch/OpenCV threads")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per stage")
    parser.add_argument(
        "--folder-images", type=int, default=52, help="photos for the folder throughput (0: skip)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    load_before = os.getloadavg()[0]
    photos = folder_photos(args.folder_images) if args.folder_images else []

    image = cv2.resize(read_image(IMAGE), SIZE, interpolation=cv2.INTER_AREA)
    keypoints = DoGDetector(max_keypoints=NUM_KEYPOINTS).detect(image).xy
    if len(keypoints) < NUM_KEYPOINTS:
        raise SystemExit(f"{IMAGE}: only {len(keypoints)} DoG keypoints, {NUM_KEYPOINTS} needed")
    dog = DoGDetector(max_keypoints=NUM_KEYPOINTS).detect(image)
    torch.manual_seed(0)
    bf16 = torch.bfloat16
    model = build_model(architecture("gift")).eval()
    windowed = build_model(architecture("gift-dw")).eval()
    on_xfeat = {
        name: load_model(name)[0]
        for name in ("gift-xf", "gift-xf-s", "gift-xf-fast", "gift-xf-lite")
    }
    default_name = DEFAULT_SETTINGS.descriptor
    default = on_xfeat[default_name] if default_name in on_xfeat else load_model(default_name)[0]
    default_bf16 = copy.deepcopy(default).set_precision(bf16) if cpu_has_native_bf16() else None
    default_label = f"{default_name} describe (the default)"
    sift = cv2.SIFT_create(nfeatures=NUM_KEYPOINTS)
    gray = to_gray(image)
    sift_describe = functools.partial(sift.detectAndCompute, gray, None)
    sift_rounds = max(7, args.repeats)
    in_turn = {
        "sift": sift_describe,
        "fp32": functools.partial(model_descriptors, default, image, dog),
    }
    if default_bf16 is not None:
        in_turn["bf16"] = functools.partial(model_descriptors, default_bf16, image, dog)
    with torch.no_grad():  # first, as in a `gift extract` process: no other model has run
        against_sift = interleaved_ratios(in_turn, "sift", sift_rounds)
    xfeat = XFeatDescriptor(*load_xfeat_net())
    xfeat_detector = XFeatDetector(max_keypoints=NUM_KEYPOINTS)
    cnn = model.extractor
    model_bf16 = copy.deepcopy(model).set_precision(bf16)
    windowed_bf16 = copy.deepcopy(windowed).set_precision(bf16)
    warps = warp_group(image, keypoints, GIFT_GRID)
    flops = cnn_flops(cnn, [img.shape[:2] for img in warps.images])

    with torch.no_grad():
        feats = group_features_from_warps(cnn, warps, CPU)
        ref = reference_features(cnn, warps).reshape(feats.shape)
        max_diff = (feats - ref).abs().max().item()
        rows = {
            "warps (25, OpenCV)": timed(
                lambda: warp_group(image, keypoints, GIFT_GRID), args.repeats
            ),
            "CNN, gift (same-size warps batched)": timed(
                lambda: group_features_from_warps(cnn, warps, CPU), args.repeats
            ),
            "CNN, gift, bf16": timed(
                lambda: group_features_from_warps(cnn, warps, CPU, dtype=bf16), args.repeats
            ),
            "CNN, gift, 25 batch-1 passes": timed(
                lambda: group_features_from_warps(cnn, warps, CPU, batched=False), args.repeats
            ),
            "CNN, naive reference (25 batch-1, NCHW)": timed(
                lambda: reference_features(cnn, warps), args.repeats
            ),
            "group CNN + bilinear pooling": timed(lambda: model.embedder(feats), args.repeats),
            "group CNN + bilinear pooling, bf16": timed(
                lambda: model.embedder(feats.to(bf16)), args.repeats
            ),
            "gift describe, total, fp32": timed(
                lambda: model_descriptors(model, image, keypoints), args.repeats
            ),
            "gift describe, total, bf16": timed(
                lambda: model_descriptors(model_bf16, image, keypoints), args.repeats
            ),
            "gift describe, fp32, passes in order": in_order_timed(
                lambda: model_descriptors(model, image, keypoints), args.repeats
            ),
            "gift describe, fp32, PyTorch norm": torch_norm_timed(
                lambda: model_descriptors(model, image, keypoints), args.repeats
            ),
            "gift-dw describe (11x8 group), fp32": timed(
                lambda: model_descriptors(windowed, image, dog), args.repeats
            ),
            "gift-dw describe, fp32, passes in order": in_order_timed(
                lambda: model_descriptors(windowed, image, dog), args.repeats
            ),
            "gift-dw describe, fp32, PyTorch norm": torch_norm_timed(
                lambda: model_descriptors(windowed, image, dog), args.repeats
            ),
            "gift-dw describe (11x8 group), bf16": timed(
                lambda: model_descriptors(windowed_bf16, image, dog),
                args.repeats,
            ),
            "gift-xf describe (11x8 group, XFeat), fp32": timed(
                lambda: model_descriptors(on_xfeat["gift-xf"], image, dog), args.repeats
            ),
            "gift-xf-s describe (11x5 group), fp32": timed(
                lambda: model_descriptors(on_xfeat["gift-xf-s"], image, dog), args.repeats
            ),
            f"{default_label}, fp32": timed(
                lambda: model_descriptors(default, image, dog), args.repeats
            ),
            **(
                {
                    f"{default_label}, bf16": timed(
                        lambda: model_descriptors(default_bf16, image, dog), args.repeats
                    )
                }
                if default_bf16 is not None
                else {}
            ),
            "xfeat describe (at the DoG keypoints)": timed(
                lambda: xfeat.describe(image, dog), args.repeats
            ),
            "xfeat detect + describe (its keypoints)": timed(
                lambda: xfeat.describe(image, xfeat_detector.detect(image)), args.repeats
            ),
        }
    rows["OpenCV SIFT detect+describe"] = timed(sift_describe, args.repeats)
    describes = {
        name: functools.partial(model_descriptors, model, image, dog)
        for name, model in {"gift-dw": windowed, **on_xfeat}.items()
    }
    ratios = interleaved_ratios(describes, "gift-dw", max(3, args.repeats))
    profiles = {
        name: stage_profile(model, image, dog, args.repeats) for name, model in on_xfeat.items()
    }
    rates = matmul_rates(args.repeats)
    matmul = max(rates.values())
    throughput = folder_throughput(photos, args.threads) if photos else {}
    load_after = os.getloadavg()[0]

    print(
        f"gift speed: {IMAGE.name} resized to {SIZE[0]}x{SIZE[1]}, {NUM_KEYPOINTS} DoG keypoints, "
        f"{args.threads} threads, torch {torch.__version__}, median (min) of {args.repeats}"
    )
    env = ", ".join(f"{k}={os.environ.get(k, '')}" for k in ENV_KEYS)
    print(f"  CPU: {cpu_description()}")
    print(f"  {env}, load average {load_before:.1f} -> {load_after:.1f}")
    for name, (median, best) in rows.items():
        print(f"  {name:<42} {1e3 * median:8.1f} ms  ({1e3 * best:7.1f})")
    print(
        f"  float32 matmul: torch {rates['torch']:.0f} GFLOP/s, numpy {rates['numpy']:.0f} GFLOP/s"
    )
    sift_median = rows["OpenCV SIFT detect+describe"][0]
    for name, stages in profiles.items():
        print(f"  {name} describe, stage by stage (median; FLOPs; rate against torch's matmul):")
        for stage, seconds, gflop in stages:
            rate = gflop / seconds
            print(
                f"    {stage:<42} {1e3 * seconds:8.1f} ms  {seconds / sift_median:5.1f}x SIFT  "
                f"{gflop:7.2f} GFLOP  {rate:6.1f} GFLOP/s ({100 * rate / rates['torch']:.0f} %)"
            )
    cnn_median, cnn_best = rows["CNN, gift (same-size warps batched)"]
    rate, best_rate = flops / cnn_median / 1e9, flops / cnn_best / 1e9
    ref_median = rows["CNN, naive reference (25 batch-1, NCHW)"][0]
    print(
        f"CNN stage: {flops / 1e9:.1f} GFLOP per image, {rate:.0f} GFLOP/s "
        f"({best_rate:.0f} best) = {rate / matmul:.0%} of the matmul rate {matmul:.0f} GFLOP/s "
        f"(goal {GOAL:.0%}: {'met' if rate >= GOAL * matmul else 'NOT met'}); "
        f"{ref_median / cnn_median:.2f}x the naive reference, whose output differs by "
        f"{max_diff:.1e} at most"
    )
    fp32_total = rows["gift describe, total, fp32"][0]
    bf16_total = rows["gift describe, total, bf16"][0]
    print(
        f"bf16 describe: {1e3 * bf16_total:.0f} ms = {bf16_total / fp32_total:.2f} of fp32 "
        "(bars: AMX <= 0.33 and <= 150 ms; AVX-512-BF16 only <= 0.67)"
    )
    for label, (median, _) in rows.items():
        if label.startswith(default_label):
            print(f"{label} / SIFT's detect + describe: {median / sift_median:.1f}x (bar: <= 4)")
    for precision in [name for name in in_turn if name != "sift"]:
        median, low, high = against_sift[precision]
        print(
            f"{default_label}, {precision} / SIFT's detect + describe, "
            f"timed in turn over {sift_rounds} rounds: {median:.1f}x ({low:.1f}-{high:.1f})"
        )
    rounds = max(3, args.repeats)
    for name in on_xfeat:
        median, low, high = ratios[name]
        bar = " (bar: <= 0.5)" if name == "gift-xf" else ""
        print(
            f"{name} describe / gift-dw's, fp32, timed in turn over {rounds} rounds: "
            f"{median:.2f} ({low:.2f}-{high:.2f}){bar}"
        )
    for label, rate in throughput.items():
        print(
            f"folder throughput, gift extract ({args.folder_images} photos 480x360, "
            f"{NUM_KEYPOINTS} DoG, whole process), {label}: {rate:.2f} images/s"
        )
    if throughput:
        ratio = throughput[f"{DEFAULT_SETTINGS.descriptor} (the default)"] / throughput["sift"]
        print(f"folder throughput, the default / SIFT's: {ratio:.2f} (bar: >= 0.33)")


if __name__ == "__main__":
    main()
