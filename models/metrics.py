"""A training step's logged numbers: its scalar loss parts as Python floats."""

from __future__ import annotations

import torch


def host_floats(parts: dict[str, torch.Tensor]) -> dict[str, float]:
    """Scalar loss parts -> Python floats for logging, read from the device in one transfer;
    NaN for meta tensors, which hold no values (tests/test_meta_device.py runs steps on them)."""
    flat = torch.stack([v.detach().float().reshape(()) for v in parts.values()])
    values = [float("nan")] * len(parts) if flat.is_meta else flat.tolist()
    return dict(zip(parts, values, strict=True))


__all__ = ["host_floats"]
