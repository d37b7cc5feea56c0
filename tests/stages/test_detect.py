"""`sfcli detect`: streaming detection equals features -> costvolume -> eval; history at scene starts and over
dropped keyframes; a missing image, a killed run, the outputs.

The session's shared tiny pipeline (``tiny_pipeline`` in conftest.py: 2 scenes of 4 keyframes, one per split;
synth -> ingest -> a 4-step encoder -> features -> costvolume (T = 2) -> a 2-step fusion) is the staged path the
streaming detector must reproduce.
"""
from __future__ import annotations

import json
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import one_line_error
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint, load_stage_checkpoint, save_checkpoint
from pipelines.data.history_store import VolumeDataset
from pipelines.data.reader import IngestReader
from pipelines.data.scenes import scene_bounds
from pipelines.evaluation.heldout import predict
from pipelines.inference import streaming as det
from pipelines.model.checkpoints import FUSION_STAGES, load_fusion
from sfcli.cli import app

FRAMES = 2
BOX_KEYS = ("center", "size", "yaw", "velocity", "label", "score")


@pytest.fixture(scope="module")
def w(tiny_pipeline) -> types.SimpleNamespace:
    """The shared tiny pipeline (read-only) and what the tests read of its ingest store."""
    t = tiny_pipeline
    assert t.frames == FRAMES
    p = types.SimpleNamespace(data=t.data, ingest=t.ingest, encoder=t.encoder, features=t.features, cv=t.cv,
                              fusion=t.fusion, cfg=t.cfg)
    p.store = stores.open_store(p.ingest)
    p.bounds = scene_bounds(p.store, p.ingest)
    p.timestamp = np.asarray(p.store["samples/timestamp"][:])
    p.reader = IngestReader(p.ingest)
    return p


def detector(w, **kw) -> det.StreamingDetector:
    return det.build_detector(w.encoder, w.fusion, torch.device("cpu"), **kw)


@pytest.fixture(scope="module")
def streamed(w) -> list[det.FrameResult]:
    """Every row of both scenes, streamed, volumes kept."""
    return det.walk(detector(w, keep_volume=True), w.reader, [np.arange(a, b) for a, b in w.bounds])


def same_boxes(a: dict, b: dict, where: str) -> None:
    """The same boxes, in the same order, within float16 tolerance."""
    assert len(a["score"]) == len(b["score"]), where
    for k in BOX_KEYS:
        np.testing.assert_allclose(np.asarray(a[k], np.float64), np.asarray(b[k], np.float64), rtol=1e-3, atol=2e-3,
                                   err_msg=f"{where} {k}")


# ----------------------------------------------------------------------------- equal to the staged path
def test_streaming_equals_features_costvolume_eval(w, streamed) -> None:
    rows = np.arange(len(w.timestamp))
    assert [r.row for r in streamed] == rows.tolist()
    head = load_stage_checkpoint(w.fusion, FUSION_STAGES, "train")
    assert head["frames"] == FRAMES == streamed[0].volume.shape[0] - 1   # T comes from the head checkpoint
    ds = VolumeDataset(w.cv, w.ingest, rows, w.cfg, train=False)
    _, model = load_fusion(w.fusion, torch.device("cpu"))
    # Batch 1, as the stream runs: the 2-step head scores hundreds of boxes alike (~0.102), so the last-bit
    # differences of another batch size would only reorder those ties.
    staged = predict(model, ds, 1, torch.device("cpu"))
    assert sum(len(p["score"]) for p in staged) > 0                    # something to compare
    for r, item, pred in zip(streamed, (ds[(i, 0)] for i in rows), staged):
        np.testing.assert_array_equal(r.ages, item["ages"].numpy(), err_msg=f"row {r.row} ages")
        np.testing.assert_allclose(r.volume.astype(np.float32), item["volume"].numpy(), rtol=2e-3, atol=2e-3,
                                   err_msg=f"row {r.row} volume")
        same_boxes(r.boxes, pred, f"row {r.row}")


# ----------------------------------------------------------------------------- history
def test_a_scene_boundary_resets_history(w, streamed) -> None:
    d = detector(w, keep_volume=True)
    (a0, a1), (b0, _) = w.bounds
    for row in range(a0, a1):                                  # the whole first scene, then the second's first row
        last, _ = d.step(w.reader, row)
    assert last.history == FRAMES and last.ages[1] > 0
    first, _ = d.step(w.reader, int(b0))
    assert first.history == 0
    np.testing.assert_array_equal(first.ages, np.zeros(FRAMES + 1, np.float32))
    for j in range(1, FRAMES + 1):                             # every slot repeats the scene's first frame
        np.testing.assert_allclose(first.volume[j].astype(np.float32), first.volume[0].astype(np.float32), atol=1e-3)
    fresh = streamed[int(b0)]                                  # a detector that never saw the first scene
    np.testing.assert_array_equal(first.volume, fresh.volume)
    same_boxes(first.boxes, fresh.boxes, "scene start")


def test_a_dropped_keyframe_gets_its_true_age(w, monkeypatch) -> None:
    a0, a1 = w.bounds[0]
    assert a1 - a0 >= 4
    kept = [a0, a0 + 1, a0 + 3]                                # keyframe a0 + 2 is missing
    d = detector(w)
    seen = []
    forward = d.fusion.forward
    monkeypatch.setattr(d.fusion, "forward", lambda batch: seen.append(batch["ages"][0].numpy().copy())
                        or forward(batch))
    results = det.walk(d, w.reader, [np.array(kept)])
    t = w.timestamp
    want = np.array([0.0, (t[a0 + 3] - t[a0 + 1]) / 1e6, (t[a0 + 3] - t[a0]) / 1e6], np.float32)
    np.testing.assert_array_equal(seen[-1], want)
    np.testing.assert_array_equal(results[-1].ages, want)
    assert want[1] > (t[a0 + 1] - t[a0]) / 1e6 * 1.5         # the gap is really larger than one step
    assert results[-1].history == FRAMES


# ----------------------------------------------------------------------------- the command
def args(w, out: Path, *extra: str) -> list[str]:
    return ["detect", "--ingest", w.ingest, "--encoder", str(w.encoder), "--fusion", str(w.fusion), "--out", str(out),
            "--device", "cpu", "-q", *extra]


def test_outputs_timing_metrics_video_and_refusal(w, cli, tmp_path) -> None:
    out = tmp_path / "detect"
    result = cli.invoke(app, args(w, out, "--video"))
    assert result.exit_code == 0, (result.output, result.exception)
    val = np.flatnonzero(np.asarray(w.store["samples/split"][:]) ==
                         list(w.store.attrs["splits"]).index(w.cfg.synth.val_split))
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == len(val) and timing["history_frames"] == FRAMES and timing["fps"] > 0
    assert set(timing["phases_ms"]) == set(det.PHASES)
    for phase in det.PHASES:
        assert set(timing["phases_ms"][phase]) >= {"median", "p90"}
    assert timing["total_ms"]["p90"] >= timing["total_ms"]["median"] > 0
    sub = json.loads((out / "results_nusc.json").read_text())
    tokens = {str(t) for t in np.asarray(w.store["samples/token"][:])[val]}
    assert set(sub["results"]) == tokens
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert {"mean_ap", "nd_score"} <= set(summary) and (out / "metrics_details.json").is_file()
    videos = sorted(p for p in out.iterdir() if p.suffix in (".mp4", ".gif"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
    one_line_error(cli.invoke(app, args(w, out)), str(out), "--overwrite")
    assert (out / "timing.json").is_file()                     # the refusal left it alone


def test_a_missing_image_is_one_line_exit_2(w, cli, tmp_path) -> None:
    moved = tmp_path / "data"
    shutil.copytree(w.data, moved)
    b0 = int(w.bounds[1][0])                                   # the val scene's first keyframe, second camera
    gone = moved / str(np.asarray(w.store["samples/image_path"][b0])[1])
    gone.unlink()
    out = tmp_path / "detect"
    one_line_error(cli.invoke(app, args(w, out, "--images-root", str(moved))), str(gone))
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_a_killed_run_is_not_taken_as_complete(w, cli, tmp_path, monkeypatch) -> None:
    out = tmp_path / "detect"
    step, calls = det.StreamingDetector.step, []

    def dies_on_frame_3(self, reader, row):
        calls.append(row)
        if len(calls) == 3:
            raise RuntimeError("killed")
        return step(self, reader, row)

    monkeypatch.setattr(det.StreamingDetector, "step", dies_on_frame_3)
    result = cli.invoke(app, args(w, out))
    assert result.exit_code == 1 and "killed" in result.stderr
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()
    monkeypatch.setattr(det.StreamingDetector, "step", step)
    partial = out.with_name(out.name + ".partial")             # what a SIGKILL leaves behind
    partial.mkdir()
    (partial / "timing.json").write_text("{}")
    result = cli.invoke(app, args(w, out))
    assert result.exit_code == 0, (result.output, result.exception)
    assert not partial.exists() and json.loads((out / "timing.json").read_text())["frames"] > 0


def test_phase2_checkpoints_under_their_old_name_still_load(w, cli, tmp_path) -> None:
    """A phase-2 checkpoint written as stage 'head' (before 'fusion') loads in eval and detect; --head still works."""
    old = load_checkpoint(w.fusion)
    assert old["stage"] == "fusion"
    save_checkpoint(tmp_path / "head.pt", {**old, "stage": "head"})
    _, model = load_fusion(tmp_path / "head.pt", torch.device("cpu"))
    _, new = load_fusion(w.fusion, torch.device("cpu"))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), new.state_dict().values()))
    out = tmp_path / "detect"
    result = cli.invoke(app, ["detect", "--ingest", w.ingest, "--encoder", str(w.encoder), "--fusion",
                              str(tmp_path / "head.pt"), "--out", str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, (result.output, result.exception)
    assert (out / "timing.json").is_file()
