"""The compute precision of the networks: ``fp32``, ``bf16`` or ``auto``.

``auto`` picks bfloat16 where the hardware runs it natively (a CPU with AMX-BF16 or
AVX-512 BF16, or a CUDA device with bf16 support) and float32 elsewhere. Only the
compute runs in bfloat16: weights, InstanceNorm statistics, L2 normalisations and the
descriptors written to files stay float32 (giftcli/model/networks.py).
"""

from __future__ import annotations

import torch

PRECISIONS = ("auto", "fp32", "bf16")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bf16 matrix hardware that oneDNN uses (AMX-BF16, AVX-512 BF16)."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def resolve_precision(choice: str, device: torch.device | str = "cpu") -> str:
    """``auto`` -> ``bf16`` or ``fp32`` for ``device``; ``fp32``/``bf16`` as given.

    Raises:
        ValueError: an unknown choice.
    """
    if choice not in PRECISIONS:
        raise ValueError(f"unknown precision {choice!r}; choose from {list(PRECISIONS)}")
    if choice != "auto":
        return choice
    device = torch.device(device)
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_native_bf16() else "fp32"
