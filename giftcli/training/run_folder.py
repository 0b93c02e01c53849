"""A training run's folder: its checkpoints, loss log, and the settings and images it was
started with (a resumed run must have the same)."""

from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path

from ..runtime.atomic import atomic_write_text
from ..runtime.errors import GiftError
from ..runtime.settings_diff import changed_settings

logger = logging.getLogger("giftcli")

COMPUTE_SETTINGS = ("precision",)
"""Settings that change how a run computes, not what it trains: a resumed run may
change them (e.g. bf16 started on a CPU with bf16 units, continued in fp32 on one
without), at the price of bit-identity with an uninterrupted run."""


class RunMismatchError(GiftError, ValueError):
    """``--resume`` with settings or images other than the run folder's."""


class RunFolder:
    """``run_dir`` (created): ``config.json``, ``data_list.txt``, ``log.csv`` and the
    ``<stage>-last.pt`` / ``<stage>-best.pt`` checkpoints."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir)
        self.path.mkdir(parents=True, exist_ok=True)

    def checkpoint(self, stage: str) -> Path:
        """The last checkpoint of ``stage`` (what a resumed run continues from)."""
        return self.path / f"{stage}-last.pt"

    def best(self, stage: str) -> Path:
        """The best-validated weights of ``stage``."""
        return self.path / f"{stage}-best.pt"

    def start(self, config_text: str, data_text: str, resume: bool) -> None:
        """Record the run's settings and images; a resumed run must have the folder's.

        Raises:
            RunMismatchError: ``resume`` with other settings or images (the first
                changed settings named).
        """
        if resume:
            for name, text in (("config.json", config_text), ("data_list.txt", data_text)):
                path = self.path / name
                if not path.exists() or path.read_text() == text:
                    continue
                if name == "config.json":
                    changed = changed_settings(json.loads(path.read_text()), json.loads(text))
                    for key, old, new in changed:
                        if key in COMPUTE_SETTINGS:
                            logger.warning(
                                "%s: resumed with %s %s (started with %s): the weights will "
                                "not be bit-identical to an uninterrupted run",
                                self.path, key, new, old,
                            )  # fmt: skip
                    changed = [c for c in changed if c[0] not in COMPUTE_SETTINGS]
                    if not changed:  # compute settings, or settings added since at None
                        continue
                    what = ", ".join(f"{k}: {old} -> {new}" for k, old, new in changed[:3])
                else:
                    what = "another list of training images"
                raise RunMismatchError(
                    f"{self.path}: cannot resume, the run was started with other settings "
                    f"({what}); use a new --run-dir or the original command"
                )
        atomic_write_text(self.path / "config.json", config_text)
        atomic_write_text(self.path / "data_list.txt", data_text)

    def log(self, row: dict) -> None:
        """Append one row to ``log.csv`` (its header first)."""
        path = self.path / "log.csv"
        new = not path.exists()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    def truncate_log(self, stage: str, step: int) -> None:
        """Drop log rows past the checkpoint being resumed from."""
        path = self.path / "log.csv"
        if not path.exists():
            return
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if not (r["stage"] == stage and int(r["step"]) > step)]
        if keep:
            out = io.StringIO()
            writer = csv.DictWriter(out, fieldnames=list(keep[0]))
            writer.writeheader()
            writer.writerows(keep)
            atomic_write_text(path, out.getvalue())
