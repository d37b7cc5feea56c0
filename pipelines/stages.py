"""Stage drivers: the stage contract (DESIGN section 8) around each stage's work.

Each driver claims its output (``--overwrite`` / ``--resume``), prints the size it is about to write,
runs the work under a :class:`StageRun`, saves the resolved config beside the output, marks the output
complete last, and prints the closing summary. The CLI calls only these.
"""
from __future__ import annotations

import json
from pathlib import Path

from pipelines import __version__, stores
from pipelines.config import Config, config_to_dict, config_to_toml, fingerprint
from pipelines.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes, human_bytes, is_url

SYNTH_RECORD = "sfcli-synth.json"
CONFIG_NAME = "sfcli-config.toml"


# ----------------------------------------------------------------------------- synth
def synth_state(out: Path) -> bool | None:
    """None if nothing is at ``out``; True if a finished synth dataset is there; False if only a partial one."""
    if (out / SYNTH_RECORD).is_file():
        return True
    if out.is_dir() and any(out.iterdir()):
        raise StageError(f"{out}: exists and is not an sfcli synth dataset; refusing to touch it, choose another path")
    if out.with_name(out.name + ".partial").exists():
        return False
    return None


def synth_size_estimate(cfg: Config) -> int:
    """Approximate bytes a synth run writes (JPEGs ~ 0.3 B/pixel at q90, LiDAR 20 B/point)."""
    s = cfg.synth
    frames = s.scenes * s.frames
    pixels = round(1600 * s.image_scale) * round(900 * s.image_scale)
    images = frames * 6 * (1 + s.sweeps)
    return int(images * pixels * 0.3 + frames * s.lidar_beams * s.lidar_azimuths * 20 * 0.7)


def synth(out: Path, cfg: Config, preview: bool, overwrite: bool, resume: bool, run: StageRun) -> dict:
    """``sfcli synth``: render the world into ``out`` (atomically), optionally with ``out/preview.png``."""
    out = Path(out)
    state = synth_state(out)
    from pipelines.synth import generate, write_preview

    if state and preview and not overwrite:
        run.say(f"{out} is complete; writing its preview only")
    else:
        claim_output(out, overwrite, resume, state)
        s = cfg.synth
        run.say(f"{s.scenes} scenes x {s.frames} keyframes x 6 cameras at "
                f"{round(1600 * s.image_scale)}x{round(900 * s.image_scale)} = ~{human_bytes(synth_size_estimate(cfg))}")
        with atomic_dir(out) as tmp:
            stats = generate(tmp, s, run)
            record = {"stage": "synth", "package_version": __version__, "config": config_to_dict(cfg),
                      "stats": stats, "fingerprint": fingerprint({"synth": config_to_dict(cfg.synth),
                                                                   "version": __version__})}
            (tmp / CONFIG_NAME).write_text(config_to_toml(cfg))
            (tmp / SYNTH_RECORD).write_text(json.dumps(record, indent=2))
        run.bytes_written = dir_bytes(out)
        run.extra["dataset"] = str(out)
    if preview:
        with run.phase("preview"):
            png = write_preview(out, cfg.synth.version, out / "preview.png")
        run.extra["preview"] = str(png)
    return run.print_summary()


# ----------------------------------------------------------------------------- ingest
def detect_version(dataroot: Path) -> str:
    """The one table version under ``dataroot`` (a folder holding scene.json); several or none is an error."""
    if not dataroot.is_dir():
        raise StageError(f"{dataroot}: dataset root not found")
    found = sorted(p.name for p in dataroot.iterdir() if (p / "scene.json").is_file())
    if len(found) != 1:
        what = "no table folder (<version>/scene.json)" if not found else f"several versions {found}"
        raise StageError(f"{dataroot}: {what}; pass --version")
    return found[0]


def config_beside(out: str | Path) -> Path:
    """Where the resolved config of a local store or checkpoint is saved: ``<out>.config.toml``."""
    p = Path(out)
    return p.with_name(p.name + ".config.toml")


def save_config_beside(out: str, cfg: Config) -> None:
    """Write the resolved config next to a local output (stores at URLs carry it in their attributes)."""
    if not is_url(out):
        config_beside(out).write_text(config_to_toml(cfg))


def ingest(dataroot: Path, version: str | None, split: str | None, out: str, cfg: Config, overwrite: bool,
           resume: bool, run: StageRun) -> dict:
    """``sfcli ingest``: index a nuScenes-format dataset into ``out`` (a zarr store)."""
    dataroot = Path(dataroot)
    version = version or detect_version(dataroot)
    claim_output(out, overwrite, resume, stores.state(out))
    from pipelines.ingest import run_ingest

    stats = run_ingest(dataroot, version, split, out, cfg, run)
    save_config_beside(out, cfg)
    run.bytes_written = stores.stored_bytes(stores.open_store(out))
    run.extra.update({k: v for k, v in stats.items() if isinstance(v, (int, float, str, dict))})
    return run.print_summary()


# ----------------------------------------------------------------------------- demo
def demo(workdir: Path, cfg: Config, quiet: bool = False) -> dict:
    """``sfcli demo``: every stage on the embedded default, reusing stages already complete in ``workdir``."""
    from pipelines import inspect as inspect_mod

    workdir = Path(workdir)
    data, ingest_out = workdir / "data", str(workdir / "ingest.zarr")
    results: dict = {}
    if synth_state(data):
        StageRun("synth", quiet).say(f"reusing {data}")
    else:
        results["synth"] = synth(data, cfg, preview=True, overwrite=False, resume=synth_state(data) is False,
                                 run=StageRun("synth", quiet))
    if stores.state(ingest_out):
        StageRun("ingest", quiet).say(f"reusing {ingest_out}")
    else:
        results["ingest"] = ingest(data, cfg.synth.version, None, ingest_out, cfg, overwrite=False,
                                   resume=stores.state(ingest_out) is False, run=StageRun("ingest", quiet))
    if not quiet:
        inspect_mod.print_description(inspect_mod.describe(ingest_out))
        StageRun("demo").say(f"dataset {data}, preview {data / 'preview.png'}, store {ingest_out}")
    return results
