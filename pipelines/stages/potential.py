"""``sfcli potential``: the paper's localization-potential analysis (section 3) for a rig and, optionally, a dataset.

Inputs: a rig JSON in the format of the embedded nuScenes rig (``pipelines/data/nuscenes_rig.json``: image size and,
per camera, sensor -> ego translation, rotation and intrinsics), the paper's mean straight motion
(:data:`pipelines.analysis.localization.PAPER_STEP`, CAM_FRONT frame, moved into each camera through the rig) and,
with ``--ingest``, an ingest store's real camera poses and GT box centres.

Outputs in ``out``:

- ``optimal_frames.png``: (a) per camera, the best time difference k in 1..T over principal-row image column x
  depth 10-60 m, same-image projections only (white: no k projects into the past image);
- ``relative_increase.png``: (b) best-of-T potential over k = 1 (log colour scale) with the x4 contour of the
  resolution argument (1/4 -> 1/16 features);
- ``centres_reaching_1px.png`` (with ``--ingest``): (c) percent of GT centres whose projection moves >= 1 feature
  pixel at ``--stride`` (thick) and >= 1 image pixel (thin) for a 0.5 m depth change, against the number K of
  aggregated past keyframes, by camera and depth band;
- ``potential.json``: the tables, the straight-motion ``probes`` and (with ``--ingest``) the centre table;
- ``potential_grids.npz``: the full grids behind (a) and (b).

The tables and figures are :mod:`pipelines.analysis.potential`'s; this module checks the options, reads the rig
and the ingest store, writes the outputs and prints the summary.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rich.table import Table

from pipelines.analysis import potential as an
from pipelines.core import stores
from pipelines.core.contract import StageError, StageRun, atomic_file, console
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.rig import Rig, parse_rig, rig_path
from pipelines.evaluation.plots import write_png


# ----------------------------------------------------------------------------- inputs
def read_rig(path: str | Path) -> Rig:
    """A rig JSON (the embedded rig's format) -> :class:`Rig`; cameras in CAMERAS order, CAM_FRONT required."""
    try:
        rig = parse_rig(json.loads(Path(path).read_text()))
        names, _ = rig.names, rig.sensor2ego   # the transforms built here: a malformed one is this error
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StageError(f"--rig {path}: not a readable rig JSON (image_size, cameras.<name>.translation / "
                         f"rotation / camera_intrinsic): {type(e).__name__}: {e}") from None
    if "CAM_FRONT" not in names:
        raise StageError(f"--rig {path}: no CAM_FRONT camera; the straight motion is given in its frame")
    return rig


def check_options(frames: int, stride: int) -> None:
    """Refuse a time window or feature stride below 1."""
    if frames < 1:
        raise StageError(f"--frames {frames}: must be at least 1 (the largest time difference, in keyframes)")
    if stride < 1:
        raise StageError(f"--stride {stride}: must be at least 1 (image pixels per feature pixel)")


def read_ingest(url: str) -> dict[str, np.ndarray]:
    """The columns the centre table needs, and the GT centres (BEV frame) with their rows."""
    group = stores.require_complete(url, "ingest", f"sfcli ingest DATAROOT --out {url}")
    cols = {k: np.asarray(group[f"samples/{k}"][:]) for k in
            ("prev", "cam_intrinsic", "cam_sensor2ego", "cam_ego2global", "cam2bev", "image_hw")}
    off = stores.ragged_offsets(group, "boxes/center")
    cols["centre"] = np.asarray(group["boxes/center/values"][:], dtype=np.float64).reshape(-1, 3)
    cols["box_row"] = np.repeat(np.arange(len(off) - 1), np.diff(off))
    cols["cameras"] = np.array(group.attrs.get("cameras", list(CAMERAS)))
    return cols


# ----------------------------------------------------------------------------- outputs
def summary_table(rig: Rig, tables: dict, frames: int) -> Table:
    """Per camera: grid share gaining x4, median best k at 10 / 30 / 50 m and, with the centre table, K = 1 vs T."""
    table = Table(title=f"localization potential, T = {frames}")
    for col in ("camera", "gain >= x4", "best k @10/30/50 m"):
        table.add_column(col)
    centres = tables.get("centres")
    if centres:
        table.add_column(f"% >= 1 px @ stride {centres['stride']}, K = 1 -> {frames}")
    for name in rig.names:
        s = tables["straight"][name]
        best = [s["by_depth"][d]["median_optimal_k"] for d in ("10", "30", "50")]
        ks = "/".join("-" if k is None else f"{k:g}" for k in best)
        row = [name, f"{s['percent_increase_at_least_x4']}%", ks]
        if centres and name in centres["percent_stride"]:
            p = centres["percent_stride"][name]["all"]
            row.append("-" if p[0] is None else f"{p[0]:.1f} -> {p[-1]:.1f}")
        table.add_row(*row)
    return table


def write_json(path: Path, data: dict) -> None:
    """``data`` as indented JSON at ``path``, atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n")


def output_folder(out: str | Path) -> Path:
    """``out`` as a folder, made; refused where a file is there."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise StageError(f"--out {out}: a file is there; the analysis writes a folder of figures and tables")
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_outputs(out: Path, rig: Rig, grids: dict[str, np.ndarray], tables: dict, frames: int, stride: int) -> int:
    """The figures, ``potential.json`` and ``potential_grids.npz`` into ``out``; the bytes of its files."""
    write_png(out / "optimal_frames.png", an.optimal_figure(rig, grids, frames))
    write_png(out / "relative_increase.png", an.increase_figure(rig, grids, frames))
    if "centres" in tables:
        write_png(out / "centres_reaching_1px.png", an.percent_figure(tables["centres"], frames, stride))
    write_json(out / "potential.json", tables)
    with atomic_file(out / "potential_grids.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, cameras=np.array(rig.names), **{k: v for k, v in grids.items()})
    return sum(p.stat().st_size for p in out.iterdir() if p.is_file())


def potential(out: str | Path, *, ingest: str | None = None, frames: int = 16, stride: int = 16,
              rig: str | Path | None = None, run: StageRun) -> dict:
    """Run the analysis and write the figures, ``potential.json`` and ``potential_grids.npz`` into ``out``."""
    check_options(frames, stride)
    if ingest is not None and not stores.exists(ingest):
        raise StageError(f"--ingest {ingest}: no ingest store there; build one with `sfcli ingest DATAROOT --out "
                         f"{ingest}`")
    path = rig or rig_path()
    cams = read_rig(path)
    out = output_folder(out)
    run.item_name = "projections"
    with run.phase("straight motion"):
        grids = an.straight_grids(cams, frames, run)
        tables = {"rig": str(path), **an.straight_motion_tables(cams, grids, frames, stride)}
    if ingest is not None:
        with run.phase("centres"):
            tables["centres"] = an.ingest_tables(read_ingest(ingest), frames, stride, run, url=ingest)
    with run.phase("write"):
        run.bytes_written = write_outputs(out, cams, grids, tables, frames, stride)
    if not run.quiet:
        console.print(summary_table(cams, tables, frames))
    return {"tables": tables, **run.print_summary()}
