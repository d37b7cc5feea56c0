"""``sfcli export`` and ``sfcli detect --runtime onnx``: the exported graphs run by ONNX Runtime give the torch
runtime's maps and boxes; the manifest states the contract; pairs and folders that do not belong together, a
missing extra and a killed export are refused or leave nothing complete-looking.

Needs the ``export`` extra (onnx, onnxruntime, onnxscript); CI installs it."""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import one_line_error, sfcli
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.data.reader import IngestReader
from pipelines.data.scenes import scene_bounds
from pipelines.inference.export import HOST_CONTRACT
from pipelines.inference.graphs import CAMERA_INPUTS, PLAN_INPUTS, STEREO_INPUTS
from pipelines.inference.onnx_runtime import build_onnx_detector
from pipelines.inference.streaming import build_detector, walk
from sfcli.cli import app

pytest.importorskip("onnxruntime", reason="the export extra is not installed (pip install -e '.[export]')")
pytest.importorskip("onnxscript", reason="the export extra is not installed (pip install -e '.[export]')")


@pytest.fixture(scope="module")
def exported(tiny_pipeline, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "model"
    result = CliRunner().invoke(app, ["export", "--encoder", str(tiny_pipeline.encoder), "--fusion",
                                      str(tiny_pipeline.fusion), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def test_the_manifest_states_the_streaming_contract(exported, tiny_pipeline):
    manifest = json.loads((exported / "manifest.json").read_text())
    assert sorted(p.name for p in exported.iterdir()) == ["config.toml", "frame.onnx", "fusion.onnx", "manifest.json"]
    assert manifest["history_frames"] == tiny_pipeline.frames and len(manifest["cameras"]) == 6
    frame, fusion = manifest["graphs"]["frame"], manifest["graphs"]["fusion"]
    assert [i["name"] for i in frame["inputs"]] == list(CAMERA_INPUTS + STEREO_INPUTS + PLAN_INPUTS)
    assert [o["name"] for o in frame["outputs"]] == ["bev", "match"]
    assert frame["inputs"][-1] == {"name": "pair_pixel", "shape": ["pairs"], "dtype": "int64"}
    assert [i["shape"] for i in fusion["inputs"]] == [[1, 3, 16, 64, 64], [1, 3]]
    assert set(manifest["host"]) == set(HOST_CONTRACT) and "warp" in manifest["host"]["computes"]
    assert manifest["sources"]["encoder_fingerprint"] == load_checkpoint(tiny_pipeline.encoder)["fingerprint"]
    assert max(manifest["verified_max_abs_difference"].values()) < 1e-3


def test_onnx_runtime_gives_the_torch_runtime_maps_and_boxes(exported, tiny_pipeline):
    store = stores.open_store(tiny_pipeline.ingest)
    scenes = [np.arange(a, b) for a, b in scene_bounds(store, tiny_pipeline.ingest)]
    reader = IngestReader(tiny_pipeline.ingest)
    ref = walk(build_detector(tiny_pipeline.encoder, tiny_pipeline.fusion, torch.device("cpu"), keep_volume=True),
               reader, scenes)
    got = walk(build_onnx_detector(exported, keep_volume=True), reader, scenes)
    assert len(got) == len(ref) == sum(len(s) for s in scenes)
    for a, b in zip(got, ref):
        assert a.history == b.history and np.array_equal(a.ages, b.ages)
        assert np.abs(a.volume.astype(np.float32) - b.volume.astype(np.float32)).max() < 1e-2
        strong = b.boxes["score"] > 0.11  # clear of the 0.1 threshold, where a rounding can flip a box
        n = int(strong.sum())
        assert np.array_equal(a.boxes["label"][:n], b.boxes["label"][:n])
        assert np.allclose(a.boxes["score"][:n], b.boxes["score"][:n], atol=1e-3)
        assert np.allclose(a.boxes["center"][:n], b.boxes["center"][:n], atol=1e-2)


def test_detect_runtime_onnx_writes_the_torch_runtime_outputs(exported, tiny_pipeline, tmp_path):
    outs = {}
    for runtime in ("torch", "onnx"):
        args = ["detect", "--ingest", tiny_pipeline.ingest, "--out", str(tmp_path / runtime), "--quiet",
                "--device", "cpu", "--runtime", runtime]
        args += ["--model", str(exported)] if runtime == "onnx" else \
            ["--encoder", str(tiny_pipeline.encoder), "--fusion", str(tiny_pipeline.fusion)]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        outs[runtime] = tmp_path / runtime
    timing = json.loads((outs["onnx"] / "timing.json").read_text())
    assert timing["runtime"] == "onnx" and "frame.onnx" in timing["phase_notes"]["encoder + stereo"]
    metrics = {r: json.loads((o / "metrics_summary.json").read_text()) for r, o in outs.items()}
    for key in ("mean_ap", "nd_score"):
        assert abs(metrics["onnx"][key] - metrics["torch"][key]) <= 0.002


def edited_copy(exported: Path, tmp_path: Path, **changes) -> Path:
    folder = tmp_path / "edited"
    shutil.copytree(exported, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest.update(changes)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def detect_onnx(tiny_pipeline, folder: Path, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    return sfcli("detect", "--ingest", tiny_pipeline.ingest, "--runtime", "onnx", "--model", str(folder), "--out",
                 str(tmp_path / "detect"), *extra)


def test_a_manifest_of_another_history_length_is_refused(exported, tiny_pipeline, tmp_path):
    folder = edited_copy(exported, tmp_path, history_frames=5)
    one_line_error(detect_onnx(tiny_pipeline, folder, tmp_path), "T = 5", "T = 2", "sfcli export")
    assert not (tmp_path / "detect").exists()


def test_a_manifest_of_another_grid_is_refused(exported, tiny_pipeline, tmp_path):
    grid = json.loads((exported / "manifest.json").read_text())["grid"]
    folder = edited_copy(exported, tmp_path, grid={**grid, "cell": grid["cell"] * 2})
    line = one_line_error(detect_onnx(tiny_pipeline, folder, tmp_path), "(32, 32)", "(64, 64)")
    assert line.startswith("error:") and "manifest grid (32, 32)" in line
    assert not (tmp_path / "detect").exists()


def test_graphs_of_another_encoder_are_refused(exported, tiny_pipeline, tmp_path):
    other = tmp_path / "other-encoder.pt"
    save_checkpoint(other, {**load_checkpoint(tiny_pipeline.encoder), "fingerprint": "another-encoder"})
    result = detect_onnx(tiny_pipeline, exported, tmp_path, "--encoder", str(other))
    line = one_line_error(result, "another-encoder", "exported from encoder")
    assert load_checkpoint(tiny_pipeline.encoder)["fingerprint"] in line  # names the one exported from
    assert not (tmp_path / "detect").exists()


def test_export_refuses_a_fusion_checkpoint_of_another_encoder(tiny_pipeline, tmp_path):
    other = tmp_path / "other-encoder.pt"
    save_checkpoint(other, {**load_checkpoint(tiny_pipeline.encoder), "fingerprint": "another-encoder"})
    result = sfcli("export", "--encoder", str(other), "--fusion", str(tiny_pipeline.fusion), "--out",
                   str(tmp_path / "model"))
    one_line_error(result, str(tiny_pipeline.fusion), "another-encoder")
    assert not (tmp_path / "model").exists() and not (tmp_path / "model.partial").exists()


def test_without_the_extra_export_and_detect_say_what_to_install(tiny_pipeline, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    for args in (["export", "--encoder", str(tiny_pipeline.encoder), "--fusion", str(tiny_pipeline.fusion)],
                 ["detect", "--ingest", tiny_pipeline.ingest, "--runtime", "onnx", "--model", str(tmp_path)]):
        result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "out")])
        assert result.exit_code != 0
        assert 'pip install -e ".[export]"' in one_line_error(result, "onnxruntime")


def test_a_killed_export_leaves_no_complete_looking_folder(tiny_pipeline, tmp_path):
    out = tmp_path / "model"
    proc = subprocess.Popen([sys.executable, "-m", "sfcli", "export", "--encoder", str(tiny_pipeline.encoder),
                             "--fusion", str(tiny_pipeline.fusion), "--out", str(out), "--quiet"])
    partial = out.with_name("model.partial")
    deadline = time.monotonic() + 120
    while not partial.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert partial.exists() and not out.exists()
    one_line_error(detect_onnx(tiny_pipeline, partial, tmp_path), "no manifest.json", "sfcli export")
