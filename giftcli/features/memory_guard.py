"""The memory guard of ``gift extract``: what describing an image costs, what there is.

Detecting and describing an image needs memory in proportion to its pixels (after
``--resize-max``): the CNN's feature maps over the group warps for the GIFT
descriptors, one CNN pass for ``vcnn``, OpenCV's scale space for ``sift`` and the DoG
detector; and a little per keypoint. The costs (each descriptor's in
:mod:`giftcli.model.registry`) are peak resident memory above
the process's own (libraries, weights), measured with ``/usr/bin/time -v`` on the CPU
at 0.5 to 4 megapixels, with DoG and with dense grids: the largest per-megapixel figure
of any size and run, plus about 10 % (the describe passes that run side by side make
the peak vary by up to 12 % between runs; the numbers are in docs/performance.md). An
image that would need more than there is is refused with the ``--resize-max`` that
fits, instead of being killed by the kernel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..io.images import ImageError, resized_size
from ..model.registry import descriptor_spec

GB = 1e9

FIXED_BYTES = 100_000_000
"""Added to every estimate: buffers that do not grow with the image."""


class MemoryBudgetError(ImageError):
    """An image too large to describe in the memory there is; the message says what fits."""


@dataclass(frozen=True)
class DescribeCost:
    """Peak memory of detecting and describing one image with a given descriptor.

    Keypoints are at most ``max_keypoints`` plus ``keypoints_per_megapixel`` per
    megapixel (a DoG detector keeps a fixed number, a grid grows with the image).
    """

    descriptor: str
    max_keypoints: int = 0
    keypoints_per_megapixel: float = 0.0

    def estimate(self, width: int, height: int) -> int:
        """Estimated peak memory for a ``width`` x ``height`` image (as described)."""
        megapixels = width * height / 1e6
        keypoints = self.max_keypoints + self.keypoints_per_megapixel * megapixels
        return int(
            FIXED_BYTES
            + descriptor_spec(self.descriptor).bytes_per_megapixel * megapixels
            + descriptor_spec(self.descriptor).bytes_per_keypoint * keypoints
        )

    def fitting_side(self, width: int, height: int, budget: int) -> int:
        """The largest ``--resize-max`` (a multiple of 10 px) at which the image fits
        ``budget`` bytes; 0 when not even a 10 px version does."""
        low, high = 0, max(width, height) // 10  # in units of 10 px
        while low < high:
            mid = (low + high + 1) // 2
            if self.estimate(*resized_size(width, height, 10 * mid)) <= budget:
                low = mid
            else:
                high = mid - 1
        return 10 * low

    def check(self, path: Path, width: int, height: int, max_side: int | None, budget: int) -> None:
        """Refuse to describe the image at ``path`` if it would need more than ``budget``.

        Raises:
            MemoryBudgetError: naming the image, the estimate, the budget and the
                ``--resize-max`` to use.
        """
        work = resized_size(width, height, max_side)
        need = self.estimate(*work)
        if need <= budget:
            return
        side = self.fitting_side(width, height, budget)
        advice = f"use --resize-max {side} or less" if side else "free some memory"
        per_megapixel = descriptor_spec(self.descriptor).bytes_per_megapixel / GB
        raise MemoryBudgetError(
            f"{path}: describing it with {self.descriptor} at {work[0]}x{work[1]} px needs "
            f"about {need / GB:.1f} GB, more than the {budget / GB:.1f} GB available; "
            f"{advice} (about {per_megapixel:.2f} GB per megapixel)"
        )


def _meminfo_available(meminfo: Path) -> int:
    for line in meminfo.read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise ValueError(f"{meminfo}: no MemAvailable line")


def _cgroup_headroom(cgroup: Path) -> int | None:
    """What the cgroup v2 memory limit leaves (``None``: no limit, or not cgroup v2)."""
    try:
        limit = (cgroup / "memory.max").read_text().strip()
        used = int((cgroup / "memory.current").read_text())
    except (OSError, ValueError):
        return None
    return None if limit == "max" else max(0, int(limit) - used)


def available_bytes(
    meminfo: Path = Path("/proc/meminfo"), cgroup: Path = Path("/sys/fs/cgroup")
) -> int:
    """Memory this process can still take: the kernel's ``MemAvailable``, lowered to what
    a container's (cgroup v2) memory limit leaves."""
    available = _meminfo_available(meminfo)
    headroom = _cgroup_headroom(cgroup)
    return available if headroom is None else min(available, headroom)
