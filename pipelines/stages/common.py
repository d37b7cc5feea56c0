"""What the stage drivers share: claiming outputs, checkpoint checks, split selection, device choice, configs
saved beside outputs (the stage contract, docs/DESIGN.md section 8).

Each driver (one per module of :mod:`pipelines.stages`) claims its output (``--overwrite`` / ``--resume``), prints
the size it is about to write, runs the work under a :class:`StageRun`, saves the resolved config beside the
output, marks the output complete last, and prints the closing summary. The CLI calls only the drivers.
"""
from __future__ import annotations

from pathlib import Path

import torch
import zarr

from pipelines.core import stores
from pipelines.core.config import Config, config_to_toml
from pipelines.core.contract import StageError, StageRun, claim_output, is_url
from pipelines.core.distributed import Ranks, join, parse_shard, ranks_from_env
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


def join_ranks(device: str, run: StageRun) -> tuple[Ranks, torch.device]:
    """The torchrun ranks of this process (one when not under torchrun), its device, the group started;
    ranks other than 0 run quietly."""
    ranks = ranks_from_env()
    dev = pick_device(device, ranks.local_rank)
    join(ranks, dev)
    if not ranks.main:
        run.quiet = True
    return ranks, dev


def checkpoint_state(out: Path) -> bool | None:
    """None if no checkpoint and no resume state; True if ``out`` is complete; False if only ``out.resume`` is."""

    if out.is_file():
        return True
    return False if resume_path(out).is_file() else None


def data_shard(shard: str | None, device: str, run: StageRun) -> tuple[tuple[int, int], Ranks, torch.device]:
    """Which scenes this process writes: ``(i, n)`` from ``--shard i/n``, or this torchrun rank's; plus the
    ranks and the device."""
    ranks, dev = join_ranks(device, run)
    part = parse_shard(shard)
    if part and ranks.size > 1:
        raise StageError(f"--shard {shard}: not under torchrun (its ranks already split the scenes)")
    return (part or (ranks.rank, ranks.size)), ranks, dev


def claim_shared_output(out: str, overwrite: bool, resume: bool, shard: tuple[int, int], ranks: Ranks) -> str:
    """The :func:`pipelines.core.stores.open_output` mode of this process: one process or torchrun's rank 0 claims
    the output (``--overwrite`` / ``--resume``); other ranks join it; independent shards create or join it."""
    if not ranks.main:
        return "join"
    if shard[1] > 1 and ranks.size == 1:  # one of several independent --shard jobs
        if overwrite:
            raise StageError(f"--overwrite with --shard: shards never delete each other's rows; remove {out} "
                             f"first, then start every shard")
        if stores.state(out):
            raise StageError(f"{out}: output already exists and is complete; remove it to rebuild it")
        return "shard"
    return claim_output(out, overwrite, resume, stores.state(out))


def ranks_times(ranks: Ranks) -> str:
    """``"2 ranks x "`` under torchrun, else nothing (for the training banner)."""
    return f"{ranks.size} ranks x " if ranks.size > 1 else ""


def torch_seed(seed: int) -> None:
    """Seed torch's global RNG (model initialisation)."""

    torch.manual_seed(seed)


# ----------------------------------------------------------------------------- upstream stores
def open_costvolume(url: str, ingest_url: str) -> zarr.Group:
    """A complete costvolume store built from this ingest store (else a StageError naming the command)."""
    cv = stores.require_complete(url, "costvolume", "sfcli costvolume --frames T --out " + url)
    ing = stores.require_complete(ingest_url, "ingest", "sfcli ingest DATAROOT --out " + ingest_url)
    stores.require_upstream(cv, url, "ingest", ing.attrs["fingerprint"], source=ingest_url,
                            fix="rerun `sfcli features` and `sfcli costvolume` on it")
    return cv
