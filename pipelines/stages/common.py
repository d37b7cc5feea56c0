"""What the stage drivers share: claiming outputs, checkpoint checks, split selection, device choice, configs
saved beside outputs (the stage contract, docs/DESIGN.md section 8).

Each driver (one per module of :mod:`pipelines.stages`) claims its output (``--overwrite`` / ``--resume``), prints
the size it is about to write, runs the work under a :class:`StageRun`, saves the resolved config beside the
output, marks the output complete last, and prints the closing summary. The CLI calls only the drivers.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import zarr

from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.config import Config, config_from_dict, config_to_toml
from pipelines.core.contract import StageError, StageRun, claim_output, is_url
from pipelines.core.distributed import World, join, parse_shard, world_from_env
from pipelines.core.trainer import resume_path

# ----------------------------------------------------------------------------- outputs and their configs


def config_beside(out: str | Path) -> Path:
    """Where the resolved config of a local store or checkpoint is saved: ``<out>.config.toml``."""
    p = Path(out)
    return p.with_name(p.name + ".config.toml")


def save_config_beside(out: str, cfg: Config) -> None:
    """Write the resolved config next to a local output (stores at URLs carry it in their attributes)."""
    if not is_url(out):
        config_beside(out).write_text(config_to_toml(cfg))


# ----------------------------------------------------------------------------- devices, ranks, splits, checkpoints
def pick_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cpu`` / ``cuda`` / ``cuda:1`` as given. Under torchrun, ``auto``
    and ``cuda`` mean the GPU of the process's ``local_rank``."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    if name in ("auto", "cuda"):
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def join_world(device: str, run: StageRun) -> tuple[World, torch.device]:
    """The torchrun ranks of this process (one when not under torchrun), its device, the group started;
    ranks other than 0 run quietly."""
    world = world_from_env()
    dev = pick_device(device, world.local_rank)
    join(world, dev)
    if not world.main:
        run.quiet = True
    return world, dev


def checkpoint_state(out: Path) -> bool | None:
    """None if no checkpoint and no resume state; True if ``out`` is complete; False if only ``out.resume`` is."""

    if out.is_file():
        return True
    return False if resume_path(out).is_file() else None


def resolve_split(names: list[str], split: str | None, default_suffix: str) -> str:
    """The split a stage uses: ``split``, by default the store's split whose name ends with ``default_suffix``
    (``train`` for training, ``val`` for evaluation and the depth report). Anything else is refused, naming the
    splits the store has."""
    listed = ", ".join(names) or "none"
    if split is None:
        match = [n for n in names if n.endswith(default_suffix)]
        if not match:
            raise StageError(f"ingest store: no split named '*{default_suffix}' to use by default; "
                             f"pass --split (one of: {listed})")
        return match[0]
    if split not in names:
        raise StageError(f"--split {split}: not a split of this ingest store (it has: {listed})")
    return split


def split_rows(ingest: zarr.Group, split: str | None, default_suffix: str) -> np.ndarray:
    """Store rows ``[S]`` (ascending) of the split :func:`resolve_split` picks; an empty split is refused."""
    names = list(ingest.attrs.get("splits", []))
    name = resolve_split(names, split, default_suffix)
    rows = np.flatnonzero(np.asarray(ingest["samples/split"][:]) == names.index(name))
    if not len(rows):
        raise StageError(f"--split {name}: no samples of this split in the ingest store; ingest it with "
                         f"`sfcli ingest DATAROOT --split {name}`")
    return rows


def data_shard(shard: str | None, device: str, run: StageRun) -> tuple[tuple[int, int], World, torch.device]:
    """Which scenes this process writes: ``(i, n)`` from ``--shard i/n``, or this torchrun rank's; plus the
    world and the device."""
    world, dev = join_world(device, run)
    part = parse_shard(shard)
    if part and world.size > 1:
        raise StageError(f"--shard {shard}: not under torchrun (its ranks already split the scenes)")
    return (part or (world.rank, world.size)), world, dev


def claim_shared_output(out: str, overwrite: bool, resume: bool, shard: tuple[int, int], world: World) -> str:
    """The :func:`pipelines.core.stores.open_output` mode of this process: one process or torchrun's rank 0 claims
    the output (``--overwrite`` / ``--resume``); other ranks join it; independent shards create or join it."""
    if not world.main:
        return "join"
    if shard[1] > 1 and world.size == 1:  # one of several independent --shard jobs
        if overwrite:
            raise StageError(f"--overwrite with --shard: shards never delete each other's rows; remove {out} "
                             f"first, then start every shard")
        if stores.state(out):
            raise StageError(f"{out}: output already exists and is complete; remove it to rebuild it")
        return "shard"
    return claim_output(out, overwrite, resume, stores.state(out))


def ranks_times(world: World) -> str:
    """``"2 ranks x "`` under torchrun, else nothing (for the training banner)."""
    return f"{world.size} ranks x " if world.size > 1 else ""


def torch_seed(seed: int) -> None:
    """Seed torch's global RNG (model initialisation)."""

    torch.manual_seed(seed)


def load_stage_checkpoint(path: Path, stage: str, rerun: str) -> dict:
    """A complete checkpoint written by ``stage``; anything else is refused naming ``rerun``."""

    ckpt = load_checkpoint(path)
    if ckpt.get("stage") != stage:
        raise StageError(f"{path}: is a '{ckpt.get('stage')}' checkpoint, expected '{stage}'; run `{rerun}`")
    if not ckpt.get("complete"):
        raise StageError(f"{path}: checkpoint is incomplete; run `{rerun} --resume`")
    return ckpt


def stored_config(data: dict) -> Config:
    """The resolved config recorded in a checkpoint or store."""

    return config_from_dict(data, "stored config")


# ----------------------------------------------------------------------------- upstream stores
def open_costvolume(url: str, ingest_url: str) -> zarr.Group:
    """A complete costvolume store built from this ingest store (else a StageError naming the command)."""
    cv = stores.require_complete(url, "costvolume", "sfcli costvolume --frames T --out " + url)
    ing = stores.require_complete(ingest_url, "ingest", "sfcli ingest DATAROOT --out " + ingest_url)
    if cv.attrs["upstream"]["ingest"]["fingerprint"] != ing.attrs["fingerprint"]:
        raise StageError(f"{url}: was built from another ingest store than {ingest_url}; rerun `sfcli features` "
                         f"and `sfcli costvolume` on it")
    return cv


