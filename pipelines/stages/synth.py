"""``sfcli synth``: render the procedural world (:mod:`pipelines.synth`) into a nuScenes-format dataset root,
atomically, with a record of its config beside the tables."""
from __future__ import annotations

import json
from pathlib import Path

from pipelines import __version__
from pipelines.core.config import Config, config_to_dict, config_to_toml, fingerprint
from pipelines.core.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes
from pipelines.synth.preview import write_preview
from pipelines.synth.writer import generate

SYNTH_RECORD = "sfcli-synth.json"


CONFIG_NAME = "sfcli-config.toml"


def synth_state(out: Path) -> bool | None:
    """None if nothing is at ``out``; True if a finished synth dataset is there; False if only a partial one."""
    if (out / SYNTH_RECORD).is_file():
        return True
    if out.is_dir() and any(out.iterdir()):
        raise StageError(f"{out}: exists and is not an sfcli synth dataset; refusing to touch it, choose another path")
    if out.with_name(out.name + ".partial").exists():
        return False
    return None


def synth(out: Path, cfg: Config, *, preview: bool, overwrite: bool, resume: bool, run: StageRun,
          workers: int | None = None) -> dict:
    """``sfcli synth``: render the world into ``out`` (atomically) on ``workers`` processes (default: one per
    core), optionally with ``out/preview.png``."""
    out = Path(out)
    state = synth_state(out)

    if state and preview and not overwrite:
        run.say(f"{out} is complete; writing its preview only")
    else:
        claim_output(out, overwrite, resume, state)
        with atomic_dir(out) as tmp:  # generate prints the size it is about to write
            stats = generate(tmp, cfg.synth, run, workers=workers)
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
