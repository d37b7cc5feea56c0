"""Numeric precision of training: float32 (the default), float64 (exactness checks, e.g. DDP against one
process) or bfloat16 (autocast: parameters, optimiser and gradients stay float32, convolutions and matrix products
run in bfloat16 where the CPU or GPU has it). Float16 features read from stores are computed on in at least
float32, and so are the parts that accumulate: splat sums, stereo correlation and the losses
(:func:`full_precision`); batch norm keeps float32 weights and running statistics."""
from __future__ import annotations

import contextlib
import functools
from typing import Callable, Iterator

import torch
from torch import Tensor

DTYPES = {"float32": torch.float32, "float64": torch.float64, "bfloat16": torch.float32}  # parameter dtype
AUTOCAST = {"bfloat16": torch.bfloat16}  # precisions that run the forward pass under autocast


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The forward pass's context for ``precision``: autocast to bfloat16 on ``device``'s type, else nothing."""
    if precision not in AUTOCAST:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=AUTOCAST[precision])


def batchnorm_in_float32(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` with every batch norm fed at least float32 (under autocast a convolution hands it bfloat16): its
    statistics and its backward pass, which subtracts batch means, stay in float32. Returns ``model``."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and not getattr(m, "_sfcli_fp32", False):
            m.register_forward_pre_hook(lambda _, args: tuple(_widen(a) for a in args))
            m._sfcli_fp32 = True
    return model


def convolutions_channels_last(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` with every 2D convolution's weight in channels_last memory format (values unchanged; oneDNN then
    runs the convolutions channels-last). Returns ``model``."""
    for conv in (m for m in model.modules() if isinstance(m, torch.nn.Conv2d)):
        conv.weight.data = conv.weight.data.contiguous(memory_format=torch.channels_last)
    return model


def full_precision(fn: Callable) -> Callable:
    """``fn`` with autocast off and its floating-point tensor arguments in at least float32 (accumulating ops)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(torch.is_autocast_enabled(d) for d in ("cpu", "cuda")):  # the float32 path: nothing to walk
            return fn(*args, **kwargs)
        first = _first_tensor((args, kwargs))
        if first is None or not torch.is_autocast_enabled(first.device.type):
            return fn(*args, **kwargs)
        with torch.autocast(first.device.type, enabled=False):
            return fn(*_widen(args), **_widen(kwargs))
    return wrapper


def _first_tensor(obj: object) -> Tensor | None:
    """The first tensor in nested tuples / lists / dicts (None if there is none)."""
    if torch.is_tensor(obj):
        return obj
    items = obj.values() if isinstance(obj, dict) else obj if isinstance(obj, (list, tuple)) else ()
    return next((t for t in map(_first_tensor, items) if t is not None), None)


def _widen(obj: object) -> object:
    """Nested tuples / lists / dicts with every floating-point tensor in at least float32."""
    if torch.is_tensor(obj):
        return at_least_float32(obj) if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: _widen(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_widen(v) for v in obj)
    return obj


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
