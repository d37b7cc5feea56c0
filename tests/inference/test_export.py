"""``sfcli export``, ``sfcli detect --runtime onnx`` and ``sfcli-runtime``: the exported graphs run by ONNX Runtime
give the torch runtime's boxes, with torch or without it (an import blocker); the manifest states the contract; a
dropped camera is skipped alike by both runtimes; pairs and folders that do not belong together, a missing extra
and a killed export or runtime are refused or leave nothing complete-looking.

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

from conftest import REPO, one_line_error, runtime_command, sfcli, sfcli_runtime
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.reader import IngestReader
from pipelines.data.scenes import scene_bounds
from pipelines.inference.export import HOST_CONTRACT
from pipelines.inference.graphs import CAMERA_INPUTS, PLAN_INPUTS, STEREO_INPUTS
from pipelines.inference.onnx_runtime import build_onnx_detector
from pipelines.inference.streaming import build_detector, walk
from sfcli.cli import app
from sfcli_runtime import FORMAT, Refused, Runtime
from sfcli_runtime.ingest import IngestSource
from sfcli_runtime.loop import PHASES as RUNTIME_PHASES

sys.path.insert(0, str(REPO / "benchmarks"))
from ablate_missing_camera import unreadable_copy  # noqa: E402 (benchmarks/: the images cut the same way)

pytest.importorskip("onnxruntime", reason="the export extra is not installed (pip install -e '.[export]')")
pytest.importorskip("onnxscript", reason="the export extra is not installed (pip install -e '.[export]')")


@pytest.fixture(scope="module")
def exported(tiny_pipeline, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "model"
    result = CliRunner().invoke(app, ["export", "--encoder", str(tiny_pipeline.encoder), "--fusion",
                                      str(tiny_pipeline.fusion), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def torch_detect(tiny_pipeline, tmp_path_factory) -> Path:
    """``sfcli detect`` (torch runtime) over the tiny pipeline's val split."""
    out = tmp_path_factory.mktemp("detect") / "torch"
    result = CliRunner().invoke(app, ["detect", "--ingest", tiny_pipeline.ingest, "--out", str(out), "--quiet",
                                      "--device", "cpu", "--encoder", str(tiny_pipeline.encoder), "--fusion",
                                      str(tiny_pipeline.fusion)])
    assert result.exit_code == 0, result.output
    return out


def test_the_manifest_states_the_streaming_contract(exported, tiny_pipeline):
    manifest = json.loads((exported / "manifest.json").read_text())
    assert sorted(p.name for p in exported.iterdir()) == ["config.toml", "frame.onnx", "fusion.onnx", "manifest.json"]
    assert manifest["format"] == FORMAT and manifest["history_frames"] == tiny_pipeline.frames
    assert len(manifest["cameras"]) == 6
    frame, fusion = manifest["graphs"]["frame"], manifest["graphs"]["fusion"]
    assert [i["name"] for i in frame["inputs"]] == list(CAMERA_INPUTS + STEREO_INPUTS + PLAN_INPUTS)
    assert [o["name"] for o in frame["outputs"]] == ["bev", "match"]
    assert frame["inputs"][-2] == {"name": "pair_pixel", "shape": ["pairs"], "dtype": "int64"}
    assert frame["inputs"][-1] == {"name": "cell_ptr", "shape": [64 * 64 + 1], "dtype": "int64"}
    assert [(i["name"], i["shape"], i["dtype"]) for i in fusion["inputs"]] == [
        ("maps", [1, 3, 16, 64, 64], "float16"), ("theta", [1, 2, 2, 3], "float32"), ("ages", [1, 3], "float32")]
    assert set(manifest["host"]) == set(HOST_CONTRACT) and "warp" in manifest["host"]["computes"]
    assert manifest["runtime"]["match_stride"] == 4 and manifest["runtime"]["decode"]["max_pool"] is True
    assert manifest["sources"]["encoder_fingerprint"] == load_checkpoint(tiny_pipeline.encoder)["fingerprint"]
    assert max(manifest["verified_max_abs_difference"].values()) < 1e-3


def test_onnx_runtime_gives_the_torch_runtime_boxes(exported, tiny_pipeline):
    store = stores.open_store(tiny_pipeline.ingest)
    scenes = [np.arange(a, b) for a, b in scene_bounds(store, tiny_pipeline.ingest)]
    reader = IngestReader(tiny_pipeline.ingest)
    ref = walk(build_detector(tiny_pipeline.encoder, tiny_pipeline.fusion, torch.device("cpu")), reader, scenes)
    got = walk(build_onnx_detector(exported, tiny_pipeline.ingest), reader, scenes)
    assert len(got) == len(ref) == sum(len(s) for s in scenes)
    for a, b in zip(got, ref):
        assert a.history == b.history and np.array_equal(a.ages, b.ages)
        strong = b.boxes["score"] > 0.11  # clear of the 0.1 threshold, where a rounding can flip a box
        n = int(strong.sum())
        assert np.array_equal(a.boxes["label"][:n], b.boxes["label"][:n])
        assert np.allclose(a.boxes["score"][:n], b.boxes["score"][:n], atol=1e-3)
        assert np.allclose(a.boxes["center"][:n], b.boxes["center"][:n], atol=1e-2)


def test_detect_runtime_onnx_writes_the_torch_runtime_outputs(exported, tiny_pipeline, torch_detect, tmp_path):
    args = ["detect", "--ingest", tiny_pipeline.ingest, "--out", str(tmp_path / "onnx"), "--quiet", "--device",
            "cpu", "--runtime", "onnx", "--model", str(exported)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    timing = json.loads((tmp_path / "onnx" / "timing.json").read_text())
    assert timing["runtime"] == "onnx" and "frame.onnx" in timing["phase_notes"]["frame graph"]
    assert timing["dropped_images"] == [] and timing["missing_camera"] == "fail"
    metrics = {r: json.loads((o / "metrics_summary.json").read_text())
               for r, o in (("onnx", tmp_path / "onnx"), ("torch", torch_detect))}
    for key in ("mean_ap", "nd_score"):
        assert abs(metrics["onnx"][key] - metrics["torch"][key]) <= 0.002


def matched_differences(a: Path, b: Path) -> dict:
    """Two ``results_nusc.json``: per sample the box counts' difference, and each box of ``a`` matched to the nearest
    box of ``b`` of its class: the largest centre and score differences."""
    ra, rb = (json.loads((p / "results_nusc.json").read_text())["results"] for p in (a, b))
    assert set(ra) == set(rb)
    worst = {"count": 0, "centre": 0.0, "score": 0.0}
    for token, boxes in ra.items():
        other = rb[token]
        worst["count"] = max(worst["count"], abs(len(boxes) - len(other)))
        for box in boxes:
            same = [o for o in other if o["detection_name"] == box["detection_name"]]
            if not same:
                worst["centre"] = np.inf
                continue
            o = min(same, key=lambda o: np.abs(np.subtract(o["translation"], box["translation"])).max())
            gap = float(np.abs(np.subtract(o["translation"], box["translation"])).max())
            worst["centre"] = max(worst["centre"], gap)
            worst["score"] = max(worst["score"], abs(o["detection_score"] - box["detection_score"]))
    return worst


def test_the_runtime_without_torch_gives_the_torch_runtime_boxes(exported, tiny_pipeline, torch_detect, tmp_path):
    """``sfcli-runtime detect`` in a Python where torch, pipelines and sfcli cannot be imported: the same samples, the
    same number of boxes each, centres within 1 cm and scores within 1e-3 of ``sfcli detect`` (torch)."""
    result = sfcli_runtime("detect", "--model", str(exported), "--ingest", tiny_pipeline.ingest, "--out",
                           str(tmp_path / "rt"), "--quiet")
    assert result.returncode == 0, result.stderr
    worst = matched_differences(tmp_path / "rt", torch_detect)
    assert worst["count"] == 0 and worst["centre"] < 0.01 and worst["score"] < 1e-3, worst
    timing = json.loads((tmp_path / "rt" / "timing.json").read_text())
    assert timing["runtime"] == "sfcli-runtime" and list(timing["phases_ms"]) == list(RUNTIME_PHASES)


def mirror_with_unreadable(tiny_pipeline, tmp_path: Path, drops: list[tuple[int, int]]) -> Path:
    """The dataset's images root as links, with the images of ``(row, camera)`` cut to 64 bytes (unreadable)."""
    root = Path(stores.open_store(tiny_pipeline.ingest).attrs["dataroot"])
    paths = IngestReader(tiny_pipeline.ingest).column("image_path")
    return unreadable_copy(root, paths, drops, tmp_path / "images")


def test_a_dropped_camera_is_skipped_alike_by_both_runtimes(exported, tiny_pipeline, tmp_path):
    """CAM_FRONT unreadable on the second keyframe of the val split, CAM_BACK an empty file on the third:
    ``--missing-camera fail`` stops in one line naming one and writes nothing; ``skip`` detects every frame, warns
    once per image, lists them in timing.json, and the torch-free runtime and the torch one give the same boxes."""
    row = int(IngestSource(tiny_pipeline.ingest, cameras=CAMERAS).split_scenes(None)[0][1])
    mirror = mirror_with_unreadable(tiny_pipeline, tmp_path, [(row, 0)])
    empty = mirror / str(IngestReader(tiny_pipeline.ingest).column("image_path")[row + 1, 3])
    empty.unlink()
    empty.write_bytes(b"")  # an empty file too (an interrupted copy): CAM_BACK of the next keyframe
    common = ["--ingest", tiny_pipeline.ingest, "--images-root", str(mirror)]
    failed = sfcli_runtime("detect", "--model", str(exported), *common, "--out", str(tmp_path / "fail"), "--quiet")
    one_line_error(failed, "unreadable", "--missing-camera skip")
    assert not (tmp_path / "fail").exists()
    skipped = sfcli_runtime("detect", "--model", str(exported), *common, "--out", str(tmp_path / "rt"), "--quiet",
                            "--missing-camera", "skip")
    assert skipped.returncode == 0, skipped.stderr
    warnings = [ln for ln in skipped.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 2 and "CAM_FRONT" in warnings[0] and "CAM_BACK" in warnings[1]
    result = CliRunner().invoke(app, ["detect", *common, "--out", str(tmp_path / "torch"), "--quiet", "--device",
                                      "cpu", "--encoder", str(tiny_pipeline.encoder), "--fusion",
                                      str(tiny_pipeline.fusion), "--missing-camera", "skip"])
    assert result.exit_code == 0, result.output
    for folder in ("rt", "torch"):
        dropped = json.loads((tmp_path / folder / "timing.json").read_text())["dropped_images"]
        assert [(d["row"], d["camera"]) for d in dropped] == [(row, "CAM_FRONT"), (row + 1, "CAM_BACK")]
        assert set(dropped[0]) == {"row", "sample_token", "camera", "scene", "path"}
    worst = matched_differences(tmp_path / "rt", tmp_path / "torch")
    assert worst["count"] == 0 and worst["centre"] < 0.01 and worst["score"] < 1e-3, worst


def test_the_runtime_refuses_folders_of_another_version_or_missing_graphs(exported, tiny_pipeline, tmp_path):
    def run(folder: Path) -> subprocess.CompletedProcess:
        return sfcli_runtime("detect", "--model", str(folder), "--ingest", tiny_pipeline.ingest, "--out",
                             str(tmp_path / "out"))

    one_line_error(run(edited_copy(exported, tmp_path, format="sfcli-onnx-streaming/1")), "sfcli-onnx-streaming/1",
                   FORMAT, "sfcli export")
    (tmp_path / "edited" / "manifest.json").write_text((exported / "manifest.json").read_text())
    (tmp_path / "edited" / "fusion.onnx").unlink()
    one_line_error(run(tmp_path / "edited"), "fusion.onnx is missing")
    one_line_error(run(tmp_path / "nothing"), "no manifest.json", "sfcli export")
    assert not (tmp_path / "out").exists()


def test_the_graphs_give_one_answer_on_any_number_of_threads(exported, tiny_pipeline):
    """No scatter-add in the graphs (ONNX Runtime's parallel one races on repeated indices): two threads give one
    thread's boxes."""
    source = IngestSource(tiny_pipeline.ingest, cameras=CAMERAS)
    rows = [int(r) for r in source.split_scenes(None)[0]]
    runtimes = [Runtime(exported, threads=t) for t in (1, 2, 2)]
    for r in rows:
        one, *twos = (runtime.step(source.frame(r)).boxes for runtime in runtimes)
        for two in twos:
            assert len(one["score"]) == len(two["score"]) > 0
            assert np.allclose(one["score"], two["score"], atol=1e-5)
            assert np.allclose(one["center"], two["center"], atol=1e-4)


def test_the_runtime_refuses_an_image_of_another_size(exported, tiny_pipeline):
    runtime = Runtime(exported)
    frame = IngestSource(tiny_pipeline.ingest, cameras=runtime.settings.cameras).frame(0)
    frame.raw[2] = frame.raw[2][::2, ::2]
    with pytest.raises(Refused, match="CAM_FRONT_LEFT: image is .* but its calibration is for"):
        runtime.step(frame)


def test_a_killed_runtime_writes_nothing_that_looks_complete(exported, tiny_pipeline, tmp_path):
    out = tmp_path / "rt"
    kill_once_partial(runtime_command("detect", "--model", str(exported), "--ingest", tiny_pipeline.ingest, "--out",
                                      str(out), "--quiet"), out)
    assert out.with_name("rt.partial").exists() and not out.exists()


def kill_once_partial(command: list[str], out: Path) -> None:
    """Run ``command`` and SIGKILL it as soon as ``<out>.partial`` appears (or it ends, or 120 s pass)."""
    proc = subprocess.Popen(command)
    partial = out.with_name(out.name + ".partial")
    deadline = time.monotonic() + 120
    while not partial.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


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
    kill_once_partial([sys.executable, "-m", "sfcli", "export", "--encoder", str(tiny_pipeline.encoder), "--fusion",
                       str(tiny_pipeline.fusion), "--out", str(out), "--quiet"], out)
    partial = out.with_name("model.partial")
    assert partial.exists() and not out.exists()
    one_line_error(detect_onnx(tiny_pipeline, partial, tmp_path), "no manifest.json", "sfcli export")
