"""Lift-splat, fast (precomputed ranks + sparse products) vs naive (materialised frustum): training (forward +
backward) and in the stages (forward, inference mode).

Paper sizes: 6 nuScenes cameras (256 x 704 input, stride 16 -> 16 x 44), 112 depth bins, 80 channels,
128 x 128 BEV. Training variants: ``naive`` (:func:`splat_naive`), ``fast`` (:func:`plan_splat` + :func:`splat`
every step, as with per-sample augmentation) and ``fast_cached`` (the plan computed once). In-stage variants
(what ``costvolume`` / ``detect`` run per frame): ``stage_naive`` (:func:`splat_naive`), ``stage_cached``
(:class:`SplatPlanCache` lookup of a geometry seen before + :func:`splat`) and ``stage_per_frame`` (a geometry not
seen before every call, as when ``cam2bev`` carries each frame's camera-vs-LiDAR timing: plan + splat).
Time: wall and process-CPU medians over ``--repeats`` in this process, variants interleaved.
Peak memory: CUDA ``max_memory_allocated`` above the inputs; on CPU (Linux) the growth of the RSS
high-water mark over one step in a fresh subprocess per variant, reset after building the inputs
(``malloc_trim`` + ``/proc/self/clear_refs``).

    python benchmarks/bench_splat.py [--device cuda] [--repeats 10] [--threads 2] [--out JSON]
"""
from __future__ import annotations

import argparse
import ctypes
import functools
import gc
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from common import add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core.geometry import BevGrid
from pipelines.core.vocabulary import CAMERA_LAYOUT
from pipelines.data.rig import rig_inputs
from pipelines.model.splat import (
    SplatPlan,
    SplatPlanCache,
    depth_bin_centres,
    plan_splat,
    splat,
    splat_naive,
)

CAMERAS = sum(CAMERA_LAYOUT, ())  # front row first
IMAGE, FEAT, BINS, CHANNELS, Z_RANGE = (256, 704), (16, 44), (2.0, 58.0, 0.5), 80, (-5.0, 3.0)


def nuscenes_rig(image_size: tuple[int, int], n: int = 6, device: str = "cpu") -> tuple[torch.Tensor, ...]:
    """:func:`pipelines.data.rig.rig_inputs` of the first ``n`` cameras as float32 tensors with a batch of one:
    intrinsics ``[1, n, 3, 3]``, sensor2ego ``[1, n, 4, 4]`` (= cam2bev for a static ego), image aug
    ``[1, n, 3, 3]``."""
    arrays = rig_inputs(image_size, CAMERAS[:n])
    return tuple(torch.tensor(a, dtype=torch.float32, device=device)[None] for a in arrays)


def make_inputs(device: str) -> dict:
    """Depth probs / context (requiring grad), rig geometry, bins and a fixed upstream gradient."""
    g = torch.Generator().manual_seed(0)
    k, s2e, aug = nuscenes_rig(IMAGE, device=device)
    depth = torch.randn(1, 6, 112, *FEAT, generator=g).softmax(2).to(device).requires_grad_()
    context = torch.randn(1, 6, CHANNELS, *FEAT, generator=g).to(device).requires_grad_()
    upstream = torch.randn(1, CHANNELS, 128, 128, generator=g).to(device)
    return dict(depth=depth, context=context, k=k, s2e=s2e, aug=aug, upstream=upstream,
                depths=depth_bin_centres(*BINS, device=device), plans=SplatPlanCache())


def step(variant: str, x: dict, plan: SplatPlan | None) -> None:
    """One forward + backward of a training variant, or one inference-mode forward of a stage variant."""
    if variant.startswith("stage_"):
        return stage_lift(variant, x)
    grid = BevGrid()
    if variant == "naive":
        bev = splat_naive(x["depth"], x["context"], x["s2e"], x["k"], x["aug"], image_size=IMAGE, depths=x["depths"],
                          grid=grid, z_range=Z_RANGE)
    else:
        if variant == "fast":
            plan = plan_splat(x["s2e"], x["k"], x["aug"], image_size=IMAGE, feat_size=FEAT, depths=x["depths"],
                              grid=grid, z_range=Z_RANGE)
        bev = splat(x["depth"], x["context"], plan)
    torch.autograd.grad((bev * x["upstream"]).sum(), (x["depth"], x["context"]))


@torch.inference_mode()
def stage_lift(variant: str, x: dict) -> torch.Tensor:
    """One frame lifted as the stages do: naive, from the plan cache (seen geometry) or with a new geometry."""
    depth, context, s2e = x["depth"].detach(), x["context"].detach(), x["s2e"]
    if variant == "stage_naive":
        return splat_naive(depth, context, s2e, x["k"], x["aug"], image_size=IMAGE, depths=x["depths"],
                           grid=BevGrid(), z_range=Z_RANGE)
    if variant == "stage_per_frame":
        x["frame"] = x.get("frame", 0) + 1
        s2e = s2e.clone()
        s2e[..., 0, 3] += 1e-3 * x["frame"]          # the ego moved between the camera's and the LiDAR's time
    plan = x["plans"](s2e, x["k"], x["aug"], image_size=IMAGE, feat_size=FEAT, depths=x["depths"], grid=BevGrid(),
                      z_range=Z_RANGE)
    return splat(depth, context, plan)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def interleaved_ms(steps: dict[str, Callable[[], object]], repeats: int, device: str) -> dict[str, dict[str, float]]:
    """Median wall and process-CPU milliseconds per step, the steps run round-robin after one warm-up each
    so that load from other processes hits them alike. CPU time (summed over threads) leaves out time spent
    waiting for a core: on a shared machine, with ``--threads 1``, it is the figure to compare."""
    for fn in steps.values():
        fn()
    wall: dict[str, list[float]] = {name: [] for name in steps}
    cpu: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(repeats):
        for name, fn in steps.items():
            sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            sync(device)
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
    return {"wall_ms": {k: round(statistics.median(v), 2) for k, v in wall.items()},
            "cpu_ms": {k: round(statistics.median(v), 2) for k, v in cpu.items()}}


def cuda_peak_mb(variant: str, x: dict, plan: SplatPlan) -> float:
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    step(variant, x, plan)
    torch.cuda.synchronize()
    return (torch.cuda.max_memory_allocated() - base) / 2 ** 20


def _status_mb(field: str) -> float:
    text = Path("/proc/self/status").read_text()
    return int(text.split(field + ":")[1].split()[0]) / 1024


def rss_peak_child(variant: str, device: str) -> None:
    """Subprocess body: build the inputs, return freed memory to the OS, reset the RSS high-water mark
    (Linux ``clear_refs`` 5), run one step, print the peak RSS growth (MB)."""
    x = make_inputs(device)
    plan = plan_splat(x["s2e"], x["k"], x["aug"], image_size=IMAGE, feat_size=FEAT, depths=x["depths"], grid=BevGrid(),
                      z_range=Z_RANGE)
    if variant == "stage_cached":
        stage_lift(variant, x)  # the plan cached before the measured call
    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    Path("/proc/self/clear_refs").write_text("5")
    before = _status_mb("VmRSS")
    step(variant, x, plan)
    print(json.dumps({"peak_mb": _status_mb("VmHWM") - before}))


def cpu_peak_mb(variant: str) -> float:
    out = subprocess.run([sys.executable, __file__, "--child", variant], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mb"]


TRAINING, STAGE = ("naive", "fast", "fast_cached"), ("stage_naive", "stage_cached", "stage_per_frame")


def peak_memory(variants: tuple[str, ...], x: dict, plan: SplatPlan, device: str) -> dict[str, float]:
    """Peak MB of one call of each variant (CUDA allocator, or RSS growth in a fresh subprocess)."""
    if device.startswith("cuda"):
        stage_lift("stage_cached", x)
        return {v: round(cuda_peak_mb(v, x, plan), 2) for v in variants}
    return {v: round(cpu_peak_mb(v), 2) for v in variants}


def ratios(report: dict, base: str, variants: tuple[str, ...]) -> dict:
    """Speed-ups (wall and CPU) and memory ratios of ``variants`` against ``base``."""
    out = {}
    for v in variants:
        out[f"speedup_{v}"] = {k: round(t[base] / t[v], 2) for k, t in
                               (("wall", report["wall_ms"]), ("cpu", report["cpu_ms"]))}
        out[f"memory_ratio_{v}"] = round(report["peak_mb"][base] / max(report["peak_mb"][v], 1e-3), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = add_out(ap).parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:
        return rss_peak_child(args.child, args.device)
    x = make_inputs(args.device)
    plan = plan_splat(x["s2e"], x["k"], x["aug"], image_size=IMAGE, feat_size=FEAT, depths=x["depths"], grid=BevGrid(),
                      z_range=Z_RANGE)
    report: dict = {"device": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu",
                    "threads": torch.get_num_threads(), "cameras": 6, "bins": 112, "feat": FEAT, "channels": CHANNELS,
                    "bev": [128, 128], "frustum_points": x["depth"].numel(), "kept_points": plan.point_depth.numel(),
                    "pairs": plan.col.numel()}
    variants = TRAINING + STAGE
    report.update(interleaved_ms({v: functools.partial(step, v, x, plan) for v in variants}, args.repeats, args.device))
    report["peak_mb"] = peak_memory(variants, x, plan, args.device)
    report["plan_cache"] = {"built": x["plans"].misses, "reused": x["plans"].hits}
    report.update(ratios(report, "naive", TRAINING[1:]))
    report.update(ratios(report, "stage_naive", STAGE[1:]))
    report = {"in_stage_speedup_vs_naive": report["speedup_stage_cached"]["wall"],
              "memory_ratio_vs_naive": report["memory_ratio_stage_cached"],
              "in_stage_per_frame_speedup_vs_naive": report["speedup_stage_per_frame"]["wall"],
              "memory_ratio_per_frame_vs_naive": report["memory_ratio_stage_per_frame"], **report}
    emit(report, args.out, precision="float32")


if __name__ == "__main__":
    main()
