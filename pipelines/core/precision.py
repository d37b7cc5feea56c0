"""Numeric precision of training: ``auto`` (the shipped default: bfloat16 where the device runs it natively, else
float32; :func:`resolve_precision`), float32, float64 (exactness checks, e.g. DDP against one process) or bfloat16
(autocast: parameters, optimiser and gradients stay float32, convolutions and matrix products run in bfloat16).
Natively means CUDA with bf16, or a CPU with AVX512-BF16 or AMX; elsewhere (AVX2 or plain AVX-512) bf16 is
emulated and a step costs several times a float32 one, so ``auto`` picks float32 there. Float16 features read from
stores are computed on in at least float32, and so are the parts that accumulate: splat sums, stereo correlation
and the losses (:func:`full_precision`); batch norm keeps float32 weights and running statistics."""
from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator

import torch
from torch import Tensor

PRECISIONS = ("auto", "float32", "float64", "bfloat16")
DTYPES = {"float32": torch.float32, "float64": torch.float64, "bfloat16": torch.float32}  # parameter dtype
AUTOCAST = {"bfloat16": torch.bfloat16}  # precisions that run the forward pass under autocast


def cpu_capability() -> str:
    """torch's SIMD level of this CPU (``AVX2``, ``AVX512``, ...) and its native bf16 units, for banners and
    provenance: ``"AVX512"``, ``"AVX512 + AVX512_BF16 + AMX"``."""
    extra = [name for name, probe in (("AVX512_BF16", "_is_avx512_bf16_supported"), ("AMX", "_is_amx_tile_supported"))
             if _probe(probe)]
    return " + ".join([torch.backends.cpu.get_cpu_capability(), *extra])


def _probe(name: str) -> bool:
    """One of torch's CPU feature probes (``torch.cpu._is_*_supported``); False where this torch lacks it."""
    fn = getattr(torch.cpu, name, None)
    return bool(fn()) if fn is not None else False


def cpu_has_native_bf16() -> bool:
    """Whether this CPU runs bfloat16 natively: AVX512-BF16 or AMX."""
    return _probe("_is_avx512_bf16_supported") or _probe("_is_amx_tile_supported")


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bfloat16 natively (CUDA with bf16, or :func:`cpu_has_native_bf16`)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return device.type == "cpu" and cpu_has_native_bf16()


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision a run uses: ``auto`` -> ``bfloat16`` where ``device`` runs it natively, else ``float32``;
    anything else as given."""
    if precision != "auto":
        return precision
    return "bfloat16" if native_bf16(device) else "float32"


def precision_line(requested: str, device: torch.device) -> str:
    """One line for the banner: what ``requested`` resolves to on ``device`` and why; for an explicit bfloat16
    without native support, what it costs."""
    resolved = resolve_precision(requested, device)
    where = f"CUDA {torch.cuda.get_device_name(device)}" if device.type == "cuda" else f"CPU {cpu_capability()}"
    if requested == "auto":
        why = "native bf16" if resolved == "bfloat16" else "no native bf16"
        return f"precision auto -> {resolved} ({where}: {why})"
    if requested == "bfloat16" and not native_bf16(device):
        return (f"precision bfloat16 on {where}, which has no native bf16: autocast emulates it and a step takes "
                f"several times a float32 one (6-12x measured on AVX2); set precision = \"auto\" or \"float32\"")
    return f"precision {resolved} ({where})"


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
            setattr(m, "_sfcli_fp32", True)  # noqa: B010  (a flag: Module.__setattr__ is typed for tensors, modules)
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
