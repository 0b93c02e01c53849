"""Compare two groups of `quality.py` results (e.g. two seeds each of two settings).

Each run is ``RESULTS_DIR:DESCRIPTOR`` (the ``--results`` folder of a ``quality.py`` run
and the descriptor name in it). Prints, per validation split, each group's mean PCK@5
over its runs, the difference B - A, and how sure that difference is: a bootstrap over
the split's pairs (each pair's PCK averaged over a group's runs, then the mean
difference over resampled pairs), 5-95 %. Then each run's posed-scene errors (the
``scenes.json`` that ``posed_scenes.py --results RESULTS_DIR`` writes). This is
how campaign/EXPERIMENTS.md (second seeds) calls the equal-budget bars.

    python benchmarks/compare_runs.py \\
        --a runs/eval-study-fixed:gift runs/eval-study-fixed-s1:gift \\
        --b runs/eval-ho-as-scale:gift-dw runs/eval-ho-s1-as-scale:gift-dw
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from giftcli.data.synthetic_views import SPLITS


def load_run(spec: str) -> tuple[dict[str, dict[str, float]], dict | None]:
    """Per split, pair name -> PCK@5 of one run; and its scenes (None without them)."""
    folder, _, name = spec.rpartition(":")
    path = Path(folder) / "quality.json"
    if not folder or not path.is_file():
        raise SystemExit(f"compare_runs: {spec}: expected RESULTS_DIR:DESCRIPTOR with {path}")
    pairs: dict[str, dict[str, float]] = {s: {} for s in SPLITS}
    for row in json.loads(path.read_text())["pairs"]:
        if row["descriptor"] == name and row["split"] in pairs:
            pairs[row["split"]][row["pair"]] = row["pck"]["pck@5"]
    if not any(pairs.values()):
        raise SystemExit(f"compare_runs: {path}: no pairs of descriptor {name!r}")
    scenes_path = Path(folder) / "scenes.json"
    scenes = None
    if scenes_path.is_file():
        scenes = {k: v[name] for k, v in json.loads(scenes_path.read_text()).items() if name in v}
    return pairs, scenes


def pair_matrix(runs: list[dict[str, dict[str, float]]], split: str, keys: list[str]) -> np.ndarray:
    """(runs, pairs) PCK@5 of one split; every run must have scored the same pairs."""
    for run in runs:
        if sorted(run[split]) != keys:
            raise SystemExit(f"compare_runs: the runs did not score the same {split} pairs")
    return np.array([[run[split][k] for k in keys] for run in runs])


def compare(a: list[str], b: list[str], resamples: int = 2000, seed: int = 0) -> None:
    """Print the comparison of group B against group A (see the module docstring)."""
    runs_a, runs_b = [load_run(s) for s in a], [load_run(s) for s in b]
    rng = np.random.default_rng(seed)
    print(f"A: {', '.join(a)}\nB: {', '.join(b)}")
    print("split  mean A  mean B   B - A   5-95 % over pairs   per run A / B")
    for split in SPLITS:
        keys = sorted(runs_a[0][0][split])
        pa = pair_matrix([r[0] for r in runs_a], split, keys)
        pb = pair_matrix([r[0] for r in runs_b], split, keys)
        diff = 100 * (pb.mean(0) - pa.mean(0))
        boot = diff[rng.integers(0, len(diff), (resamples, len(diff)))].mean(1)
        lo, hi = np.percentile(boot, [5, 95])
        per_a = " ".join(f"{100 * x:.2f}" for x in pa.mean(1))
        per_b = " ".join(f"{100 * x:.2f}" for x in pb.mean(1))
        print(
            f"{split:6s} {100 * pa.mean():6.2f}  {100 * pb.mean():6.2f}  {diff.mean():+6.2f}"
            f"   {lo:+6.2f} .. {hi:+6.2f}     {per_a} / {per_b}"
        )
    for tag, group, specs in (("A", runs_a, a), ("B", runs_b, b)):
        for (_, scenes), spec in zip(group, specs, strict=True):
            for scene, m in sorted((scenes or {}).items()):
                print(
                    f"{tag} {spec} {scene}: rotation error mean {m['mean_err_R_deg']:.2f} / "
                    f"median {m['median_err_R_deg']:.3f} deg, failed {m['num_failed']}, "
                    f"AUC@5 {100 * m['auc_5deg']:.1f} %"
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", nargs="+", required=True, help="RESULTS_DIR:DESCRIPTOR ...")
    parser.add_argument("--b", nargs="+", required=True, help="RESULTS_DIR:DESCRIPTOR ...")
    parser.add_argument("--resamples", type=int, default=2000)
    args = parser.parse_args()
    compare(args.a, args.b, args.resamples)


if __name__ == "__main__":
    main()
