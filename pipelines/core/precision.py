"""Numeric precision of training: float32 (the default) or float64 (exactness checks, e.g. DDP against one
process). Float16 features read from stores are computed on in at least float32."""
from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import Tensor

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def at_least_float32(t: Tensor) -> Tensor:
    """``t`` in float32, or in its own dtype when that is wider (float64 stays float64)."""
    return t.to(torch.promote_types(t.dtype, torch.float32))


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """Within the block, tensors created without a dtype (geometry, constants) are ``dtype``."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


def cast_batch(batch: dict, device: torch.device, dtype: torch.dtype) -> dict:
    """Every tensor of a batch on ``device``; floating-point ones in ``dtype`` (others unchanged)."""
    return {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) if torch.is_tensor(v) else v
            for k, v in batch.items()}
