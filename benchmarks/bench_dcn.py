"""The cost of DCNv2 in plain torch (pipelines/model/dcn.py) against the plain 3x3 convolution it replaces, side by
side in one run: forward and forward + backward, at the reference depth net's block size and at the demo's.

    python benchmarks/bench_dcn.py [--repeats 5] [--out JSON]

Sizes: ``reference``: the R50 depth net's residual blocks (256 channels on the stride-16 map of a 256 x 704 image,
16 x 44, 6 cameras); ``demo``: the embedded synthetic config's depth net width on its stride-16 map. Prints JSON:
median ms per call of each and the ratios DCN / conv, with the CPU's capability.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core.config import load_config
from pipelines.core.precision import cpu_capability
from pipelines.model.dcn import ModulatedDeformConv2d

STRIDE = 16


def sizes() -> dict[str, tuple[int, int, int, int]]:
    """name -> (batch, channels, h, w) of a depth-net block's input."""
    cfg = load_config(None)
    h, w = cfg.data.image_size
    return {"reference": (6, 256, 256 // STRIDE, 704 // STRIDE),
            "demo": (6, cfg.model.depth_channels, h // STRIDE, w // STRIDE)}


def median_ms(fn, repeats: int) -> float:
    """Median wall milliseconds of ``fn()`` over ``repeats`` calls after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def compare(shape: tuple[int, int, int, int], repeats: int) -> dict:
    """conv vs DCN at one size: forward and forward + backward, interleaved."""
    b, c, h, w = shape
    torch.manual_seed(0)
    conv, dcn = torch.nn.Conv2d(c, c, 3, padding=1, bias=False), ModulatedDeformConv2d(c, c, 3, padding=1)
    x = torch.randn(b, c, h, w, requires_grad=True)
    out = {}
    for name, layer in (("conv", conv), ("dcn", dcn)):
        with torch.no_grad():
            out[f"{name}_forward_ms"] = round(median_ms(lambda layer=layer: layer(x), repeats), 2)
        out[f"{name}_train_ms"] = round(median_ms(lambda layer=layer: layer(x).square().mean().backward(), repeats), 2)
    out["forward_ratio"] = round(out["dcn_forward_ms"] / out["conv_forward_ms"], 2)
    out["train_ratio"] = round(out["dcn_train_ms"] / out["conv_train_ms"], 2)
    return {"input": list(shape), **out}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    a = add_out(p).parse_args()
    result = {"cpu_capability": cpu_capability(), "threads": torch.get_num_threads(),
              **{name: compare(shape, a.repeats) for name, shape in sizes().items()}}
    emit(result, a.out, precision="float32")


if __name__ == "__main__":
    main()
