"""Resolve the compute device once, from the user's choice."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .errors import GiftError

if TYPE_CHECKING:
    import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")


class DeviceError(GiftError, ValueError):
    """A device that was asked for but is not there."""


def resolve_device(choice: str | torch.device = "auto") -> torch.device:
    """``auto`` -> cuda when available, else cpu; ``cuda`` without a GPU is an error.
    A ``torch.device`` is taken as it is (already resolved)."""
    import torch

    if isinstance(choice, torch.device):
        return choice
    if choice not in DEVICE_CHOICES:
        raise ValueError(f"unknown device {choice!r}; choose from {list(DEVICE_CHOICES)}")
    if choice == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if choice == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda was asked for, but torch sees no CUDA device")
    return torch.device(choice)
