"""`sfcli potential` end to end through the CLI: the embedded rig, a tiny synthetic ingest store (the session's
shared ``tiny_world``), a rig file and the refusals. The straight-motion probes:
tests/analysis/test_potential_tables.py."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import one_line_error
from pipelines.data.rig import load_rig, rig_path
from sfcli.cli import app


@pytest.fixture(scope="module")
def ingest_url(tiny_world) -> str:
    """A tiny synthetic world (2 scenes x 4 keyframes), ingested: the session's shared one (read-only)."""
    return tiny_world.ingest


def run(*args: str):
    return CliRunner().invoke(app, ["potential", *args])


def test_embedded_rig_outputs(tmp_path: Path) -> None:
    result = run("--out", str(tmp_path), "--frames", "8", "-q")
    assert result.exit_code == 0, result.output
    for name in ("optimal_frames.png", "relative_increase.png"):
        img = cv2.imread(str(tmp_path / name))
        assert img is not None and img.shape[0] > 500 and img.shape[1] > 1200
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20              # a heat map, not a blank canvas
    assert not (tmp_path / "centres_reaching_1px.png").exists()
    tables = json.loads((tmp_path / "potential.json").read_text())
    assert tables["frames"] == 8 and "centres" not in tables
    assert set(tables["straight"]) == {c.name for c in load_rig(1.0).cameras}
    grids = np.load(tmp_path / "potential_grids.npz")
    assert grids["optimal"].shape == grids["increase"].shape == (6, len(grids["depths"]), len(grids["columns"]))
    assert grids["optimal"].max() == 8 and grids["optimal"].min() == 0      # k = 1..T; 0 where nothing projects
    front = tables["straight"]["CAM_FRONT"]["by_depth"]
    assert front["10"]["median_optimal_k"] < front["30"]["median_optimal_k"] <= front["50"]["median_optimal_k"]


def test_with_ingest(tmp_path: Path, ingest_url: str) -> None:
    result = run("--out", str(tmp_path), "--ingest", ingest_url, "--frames", "3", "--stride", "4", "-q")
    assert result.exit_code == 0, result.output
    c = json.loads((tmp_path / "potential.json").read_text())["centres"]
    assert c["frames"] == 3 and c["stride"] == 4 and c["centres"] > 10
    assert sum(v["all"] for v in c["counts"].values()) == c["centres"]
    for name, bands in c["percent_stride"].items():
        for band, pct in bands.items():
            if pct[0] is None:
                continue
            assert len(pct) == 3 and all(a <= b for a, b in zip(pct, pct[1:]))            # more K, never fewer
            assert all(s <= f for s, f in zip(pct, c["percent_full"][name][band]))         # full res reaches more
            assert all(s <= a for s, a in zip(c["percent_stride_same_camera"][name][band], pct))
    assert c["percent_full"]["all cameras"]["all"][-1] > 0
    img = cv2.imread(str(tmp_path / "centres_reaching_1px.png"))
    assert img is not None and img.shape[1] > 1000


def test_custom_rig_file(tmp_path: Path) -> None:
    """--rig: a rig JSON in the embedded format (here only the front cameras, half the image size)."""
    data = json.loads(Path(rig_path()).read_text())
    data["image_size"] = [800, 450]
    data["cameras"] = {n: c for n, c in data["cameras"].items() if n.startswith("CAM_FRONT")}
    for c in data["cameras"].values():
        c["camera_intrinsic"] = (np.array(c["camera_intrinsic"]) * [[0.5], [0.5], [1]]).tolist()
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(data))
    assert run("--out", str(tmp_path / "out"), "--rig", str(path), "--frames", "4", "-q").exit_code == 0
    tables = json.loads((tmp_path / "out" / "potential.json").read_text())
    assert set(tables["straight"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT"}
    assert tables["image_size"] == [800, 450]
    assert all(p["px_per_m"] is None for p in tables["probes"] if p["column"] == 1590.0)   # outside an 800 px image


@pytest.mark.parametrize("args, needles", [
    (["--frames", "0"], ["--frames 0", "at least 1"]),
    (["--stride", "0"], ["--stride 0"]),
    (["--ingest", "/nonexistent/ingest.zarr"], ["/nonexistent/ingest.zarr", "sfcli ingest"]),
    (["--rig", "/nonexistent/rig.json"], ["--rig /nonexistent/rig.json", "not a readable rig JSON"]),
])
def test_refusals(tmp_path: Path, args: list[str], needles: list[str]) -> None:
    line = one_line_error(run("--out", str(tmp_path / "out"), *args), *needles)
    assert len(line) < 400 and not (tmp_path / "out").exists()   # one short line, refused before anything is written


def test_refuses_out_file(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    line = one_line_error(run("--out", str(tmp_path / "f")), "--out", "a file is there")
    assert "a file is there" in line and (tmp_path / "f").read_text() == "x"   # the file is left alone


def test_refuses_bad_rig(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "bad.json" in one_line_error(run("--out", str(tmp_path / "out"), "--rig", str(bad)), "--rig", "bad.json")
    data = json.loads(Path(rig_path()).read_text())
    del data["cameras"]["CAM_FRONT"]
    bad.write_text(json.dumps(data))
    assert "CAM_FRONT" in one_line_error(run("--out", str(tmp_path / "out"), "--rig", str(bad)), "CAM_FRONT")
    assert not (tmp_path / "out").exists()
