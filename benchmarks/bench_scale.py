"""Scaling out on one machine: one process against two (torchrun ranks, or two ``--shard i/2`` jobs), side by side.

Builds a small world under ``--workdir`` with the CLI (synth -> ingest -> a 1-step encoder -> features ->
costvolume, from ``--config`` with ``--scenes`` x ``--keyframes``), then times, each in fresh processes:

- ``features`` and ``costvolume``: one process, ``torchrun --nproc-per-node 2``, and two ``--shard i/2`` jobs
  started together (wall seconds of the whole command, process start included; every store is checked equal to
  the one-process store: equal at the same thread count; float16 depth may differ in the last bit when the
  thread count differs, as here);
- phase-2 ``train``: one process of batch 2b against 2 ranks of batch b, ``--steps`` steps (samples/s over the
  steps, from the training log, so process start and set-up are left out).

A single process uses every core through torch's intra-op threads; each rank gets ``cores / 2`` threads.

    python benchmarks/bench_scale.py [--config configs/synthetic.toml] [--scenes 4] [--keyframes 8] [--steps 20]
        [--out JSON]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import REPO, add_out, emit  # (benchmarks/, the script's folder)

from pipelines.core import stores
from pipelines.core.config import config_to_toml, load_config
from pipelines.core.precision import resolve_precision

CORES = os.cpu_count() or 2


def sfcli(*args: str, ranks: int = 1, threads: int = CORES) -> subprocess.Popen:
    """Start ``sfcli ARGS`` (under torchrun when ``ranks > 1``)."""
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}"] \
        if ranks > 1 else [sys.executable]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    return subprocess.Popen([*launch, "-m", "sfcli", "-q", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def wait(*procs: subprocess.Popen) -> float:
    """Wait for every process; fail loudly on a non-zero exit. Returns the wall seconds since the call."""
    t0 = time.perf_counter()
    for p in procs:
        if p.wait() != 0:
            raise SystemExit(f"command failed: {p.args}\n{p.stderr.read()}")
    return time.perf_counter() - t0


def timed(*starters) -> float:
    """Wall seconds from starting every command (together) to the last one ending."""
    t0 = time.perf_counter()
    wait(*[start() for start in starters])
    return time.perf_counter() - t0


def max_difference(a: str, b: str) -> float:
    """Largest absolute difference over every array of two stores (inf when their fingerprints differ)."""
    ga, gb = stores.open_store(a), stores.open_store(b)
    if ga.attrs["fingerprint"] != gb.attrs["fingerprint"]:
        return float("inf")
    names = [n for n, _ in ga.arrays()]
    names += [f"frames/{n}" for n, _ in ga["frames"].arrays()] if "frames" in ga else []  # the features' group
    return max(float(np.abs(np.asarray(ga[n][:], np.float64) - np.asarray(gb[n][:], np.float64)).max(initial=0))
               for n in names)


def setup(w: Path, config: Path, scenes: int, keyframes: int, steps: int, batch: int) -> Path:
    """Write the world and the one-process stores; returns the config used."""
    base = load_config(config)
    cfg = dataclasses.replace(
        base, synth=dataclasses.replace(base.synth, scenes=scenes, val_scenes=1, keyframes=keyframes),
        train_encoder=dataclasses.replace(base.train_encoder, steps=1, batch_size=1, depth_warmup=0),
        train_fusion=dataclasses.replace(base.train_fusion, steps=steps, batch_size=batch, log_every=1,
                                         checkpoint_every=10**6))
    path = w / "bench.toml"
    path.write_text(config_to_toml(cfg))
    wait(sfcli("synth", str(w / "data"), "--config", str(path)))
    wait(sfcli("ingest", str(w / "data"), "--out", str(w / "ingest.zarr"), "--config", str(path)))
    wait(sfcli("train", "--stage", "encoder", "--ingest", str(w / "ingest.zarr"), "--out", str(w / "encoder.pt"),
               "--config", str(path), "--device", "cpu"))
    return path


def stage_args(stage: str, w: Path, out: str) -> list[str]:
    common = ["--ingest", str(w / "ingest.zarr"), "--encoder", str(w / "encoder.pt"), "--out", out,
              "--device", "cpu"]
    return ["features", *common] if stage == "features" else \
        ["costvolume", "--frames", "4", "--features", str(w / "features-1.zarr"), *common]


def bench_stage(stage: str, w: Path) -> dict:
    """One process, two torchrun ranks, two shards started together: wall seconds and equality."""
    out = {k: str(w / f"{stage}-{k}.zarr") for k in ("1", "torchrun", "shards")}
    wall = {"one_process_s": timed(lambda: sfcli(*stage_args(stage, w, out["1"]))),
            "torchrun_2_s": timed(lambda: sfcli(*stage_args(stage, w, out["torchrun"]), ranks=2,
                                                threads=max(1, CORES // 2)))}
    wall["shards_2_s"] = timed(*[lambda i=i: sfcli(*stage_args(stage, w, out["shards"]), "--shard", f"{i}/2",
                                                   threads=max(1, CORES // 2)) for i in (0, 1)])
    return {**{k: round(v, 2) for k, v in wall.items()},
            "speedup_torchrun": round(wall["one_process_s"] / wall["torchrun_2_s"], 3),
            "speedup_shards": round(wall["one_process_s"] / wall["shards_2_s"], 3),
            "max_abs_diff_torchrun_vs_one": max_difference(out["1"], out["torchrun"]),
            "max_abs_diff_shards_vs_torchrun": max_difference(out["torchrun"], out["shards"])}


def samples_per_s(log: Path, global_batch: int) -> float:
    """Training throughput over the logged steps after the first (which includes warm-up).

    Each record's ``samples_per_s`` is ``global_batch x step / t(step)`` since the loop started, so
    ``t(step) = global_batch x step / samples_per_s``.
    """
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    t = [global_batch * r["step"] / r["samples_per_s"] for r in (records[0], records[-1])]
    return global_batch * (records[-1]["step"] - records[0]["step"]) / (t[1] - t[0])


def precision_of(config: Path) -> str:
    """The precision phase 2 trains at here (the config's, ``auto`` resolved for the CPU)."""
    return resolve_precision(load_config(config).train_fusion.precision, torch.device("cpu"))


def bench_train(w: Path, config: Path, batch: int) -> dict:
    """Phase 2: one process of batch 2b against 2 ranks of batch b."""
    base = load_config(config)
    half = w / "half.toml"
    half.write_text(config_to_toml(dataclasses.replace(base, train_fusion=dataclasses.replace(base.train_fusion,
                                                                                      batch_size=batch // 2))))
    common = ["train", "--costvolume", str(w / "costvolume-1.zarr"), "--ingest", str(w / "ingest.zarr"),
              "--device", "cpu"]
    wait(sfcli(*common, "--out", str(w / "fusion-1.pt"), "--config", str(config)))
    wait(sfcli(*common, "--out", str(w / "fusion-2.pt"), "--config", str(half), ranks=2, threads=max(1, CORES // 2)))
    one, two = (samples_per_s(w / f"fusion-{k}.log.jsonl", batch) for k in ("1", "2"))
    return {"one_process_batch": batch, "ranks_2_batch_each": batch // 2, "one_process_samples_per_s": round(one, 3),
            "ranks_2_samples_per_s": round(two, 3), "speedup": round(two / one, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "synthetic.toml")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--keyframes", type=int, default=8, help="keyframes per scene")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=4, help="phase-2 batch of the single process (ranks get half)")
    ap.add_argument("--workdir", type=Path, default=None)
    a = add_out(ap).parse_args()
    w = a.workdir or Path(tempfile.mkdtemp(prefix="bench-scale-"))
    w.mkdir(parents=True, exist_ok=True)
    try:
        config = setup(w, a.config, a.scenes, a.keyframes, a.steps, a.batch)
        result = {"cores": CORES, "scenes": a.scenes, "frames_per_scene": a.keyframes,
                  "features": bench_stage("features", w), "costvolume": bench_stage("costvolume", w),
                  "train_phase2": bench_train(w, config, a.batch)}
        emit(result, a.out, precision=precision_of(config))
    finally:
        if a.workdir is None:
            shutil.rmtree(w, ignore_errors=True)


if __name__ == "__main__":
    main()
