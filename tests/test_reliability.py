"""Reliability of the CLI on the tiny world: SIGKILL part-way then --resume, provenance refusals, hostile input.

Every refusal must be exit code 2 with one line (no traceback without --debug) and must leave what is already
written intact.
"""
import dataclasses
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from conftest import assert_same_stores, one_line_error, sfcli, sfcli_here
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.core.config import config_to_toml
from pipelines.core.contract import StageRun
from pipelines.core.geometry import BevGrid
from pipelines.data.history_store import HistoryReader
from pipelines.stages.costvolume import costvolume
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth

Q = dict(quiet=True)


@pytest.fixture(scope="module")
def w(tiny_pipeline, tmp_path_factory) -> dict:
    """The shared tiny pipeline (synth -> ingest -> encoder -> features -> costvolume T=2 -> fusion, read-only) plus,
    in this module's own folder ``root`` (where the tests write), a costvolume of T=1 and a second dataset."""
    t = tiny_pipeline
    cfg = t.cfg
    root = tmp_path_factory.mktemp("reliability")
    p = {"root": root, "cfg": cfg, "config": t.config, "data": t.data, "ingest": t.ingest,
         "ingest2": str(root / "ingest2.zarr"), "encoder": t.encoder, "features": t.features, "cv": t.cv,
         "cv1": str(root / "cv1.zarr"), "fusion": t.fusion}
    other = dataclasses.replace(cfg, synth=dataclasses.replace(cfg.synth, seed=cfg.synth.seed + 1, scenes=1))
    synth(root / "data2", other, preview=False, overwrite=False, resume=False, run=StageRun("synth", **Q))
    ingest(root / "data2", version=None, split=None, out=p["ingest2"], cfg=other, overwrite=False, resume=False,
           run=StageRun("ingest", **Q))
    costvolume(p["features"], p["ingest"], p["encoder"], 1, p["cv1"], overwrite=False, resume=False, device="cpu",
               run=StageRun("cv", **Q))
    return p


def rows_done_now(out: str) -> np.ndarray | None:
    """The ``done`` flags of a store being written by another process (None while it is not readable yet)."""
    try:
        return stores.rows_done(stores.open_store(out))
    except Exception:  # noqa: BLE001 - the writer may be half-way through creating the store
        return None


def kill_when(args: list[str], ready) -> None:
    """Start ``sfcli ARGS`` and SIGKILL it as soon as ``ready()``; fail if it ends first."""
    proc = subprocess.Popen([sys.executable, "-m", "sfcli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if ready():
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            return
        time.sleep(0.002)
    proc.kill()
    pytest.fail(f"sfcli {args[0]} ended (rc {proc.returncode}) before it could be killed: {proc.stderr.read()}")


def part_way(out: str):
    def ready() -> bool:
        done = rows_done_now(out)
        return done is not None and len(done) > 0 and 2 <= done.sum() < len(done)
    return ready


# ----------------------------------------------------------------------------- 1. SIGKILL, then --resume
def kill_refuse_resume(args: list[str], out: str, downstream: list[str], downstream_out: Path,
                       rerun: str) -> np.ndarray:
    """SIGKILL ``sfcli ARGS`` part-way; the store at ``out`` is incomplete (``inspect`` says so), the ``downstream``
    stage refuses it naming ``rerun`` and writes nothing at ``downstream_out``; ``--resume`` then completes it.
    Returns the ``done`` flags ``[N]`` the kill left behind."""
    kill_when(args, part_way(out))
    assert stores.state(out) is False
    done = stores.rows_done(stores.open_store(out))
    assert json.loads(sfcli("inspect", out, "--json").stdout)["complete"] is False
    one_line_error(sfcli(*downstream), "incomplete", rerun)
    assert not downstream_out.exists()
    proc = sfcli(*args, "--resume")
    assert proc.returncode == 0, proc.stderr
    return done


def test_features_sigkill_then_resume_equals_uninterrupted(w):
    out, cv = str(w["root"] / "features-killed.zarr"), w["root"] / "cv-from-killed.zarr"
    args = ["features", "--ingest", w["ingest"], "--encoder", str(w["encoder"]), "--out", out, "--device", "cpu",
            "-q"]
    downstream = ["costvolume", "--frames", "2", "--features", out, "--ingest", w["ingest"], "--encoder",
                  str(w["encoder"]), "--out", str(cv), "--device", "cpu"]
    done = kill_refuse_resume(args, out, downstream, cv, "sfcli features")
    assert 2 <= done.sum() < len(done)  # the kill came part-way
    assert stores.state(out) is True
    assert_same_stores(w["features"], out)


def test_a_moved_dataset_is_read_with_images_root(w, tmp_path):
    """An ingest store whose dataset moved: features name --images-root, and with it give the same arrays."""
    shutil.copytree(w["data"], tmp_path / "before")
    ingest_url = str(tmp_path / "ingest.zarr")
    ingest(tmp_path / "before", version=None, split=None, out=ingest_url, cfg=w["cfg"], overwrite=False, resume=False,
           run=StageRun("ingest", **Q))
    (tmp_path / "before").rename(tmp_path / "after")
    args = ["features", "--ingest", ingest_url, "--encoder", str(w["encoder"]), "--device", "cpu", "-q", "--out"]
    one_line_error(sfcli(*args, str(tmp_path / "f.zarr")), "missing or unreadable image", "--images-root",
                   str(tmp_path / "before"))
    assert stores.state(str(tmp_path / "f.zarr")) is not True
    proc = sfcli(*args, str(tmp_path / "g.zarr"), "--images-root", str(tmp_path / "after"))
    assert proc.returncode == 0, proc.stderr
    got, want = stores.open_store(str(tmp_path / "g.zarr")), stores.open_store(w["features"])
    for name in ("frames/context", "frames/depth", "frames/ida"):
        np.testing.assert_array_equal(np.asarray(got[name][:]), np.asarray(want[name][:]), err_msg=name)


def test_costvolume_sigkill_then_resume_equals_uninterrupted(w):
    out, head = str(w["root"] / "cv-killed.zarr"), w["root"] / "h.pt"
    args = ["costvolume", "--frames", "2", "--features", w["features"], "--ingest", w["ingest"], "--encoder",
            str(w["encoder"]), "--out", out, "--device", "cpu", "-q"]
    downstream = ["train", "--costvolume", out, "--ingest", w["ingest"], "--out", str(head), "-c", str(w["config"]),
                  "--device", "cpu"]
    done = kill_refuse_resume(args, out, downstream, head, "sfcli costvolume")
    assert 2 <= done.sum() < len(done)  # the kill came part-way
    assert stores.state(out) is True
    assert_same_stores(w["cv"], out)


def test_train_encoder_sigkill_then_resume_equals_uninterrupted(w):
    """The fixture's encoder is the uninterrupted run of the same config ([train_encoder] checkpoint_every = 2)."""
    assert w["cfg"].train_encoder.checkpoint_every == 2 and w["cfg"].train_encoder.steps == 4
    ref, out = w["encoder"], w["root"] / "enc-killed.pt"
    args = ["train", "--stage", "encoder", "--ingest", w["ingest"], "--out", str(out), "-c", str(w["config"]),
            "--device", "cpu", "-q"]
    resume = out.with_name(out.name + ".resume")
    kill_when(args, resume.is_file)
    assert not out.exists() and resume.is_file() and load_checkpoint(resume)["complete"] is False
    one_line_error(sfcli(*args), "--resume")
    proc = sfcli(*args, "--resume")
    assert proc.returncode == 0, proc.stderr
    a, b = load_checkpoint(ref), load_checkpoint(out)
    assert b["complete"] is True and b["step"] == 4 and not resume.exists()
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@pytest.mark.parametrize("encoder", ["frozen", "trained"])
def test_train_fusion_sigkill_then_resume_equals_uninterrupted(w, encoder):
    """Phase 2 in either encoder mode, 4 steps with a checkpoint every 2: killed once its state is saved, refused
    without --resume, resumed to the uninterrupted run's weights (and, end to end, the same fine-tuned encoder).
    The uninterrupted run and the refusal run in this process (the CLI's one-line refusal: the encoder's test)."""
    from pipelines.core.contract import StageError
    from pipelines.stages.train import train_fusion

    root = w["root"] / f"resume-{encoder}"
    root.mkdir()
    t = dataclasses.replace(w["cfg"].train_fusion, steps=4, checkpoint_every=2, encoder=encoder)
    cfg = dataclasses.replace(w["cfg"], train_fusion=t)
    (root / "c.toml").write_text(config_to_toml(cfg))
    ref, out = root / "ref.pt", root / "killed.pt"
    train = dict(init=w["encoder"], cfg=cfg, split=None, overwrite=False, device="cpu", run=StageRun("t", **Q))
    train_fusion(w["cv"], w["ingest"], ref, resume=False, **train)
    args = ["train", "--costvolume", w["cv"], "--ingest", w["ingest"], "--init", str(w["encoder"]), "-c",
            str(root / "c.toml"), "--device", "cpu", "-q", "--out", str(out)]
    resume = out.with_name(out.name + ".resume")
    kill_when(args, resume.is_file)
    assert not out.exists() and resume.is_file()
    with pytest.raises(StageError, match="--resume"):
        train_fusion(w["cv"], w["ingest"], out, resume=False, **train)
    proc = sfcli(*args, "--resume")
    assert proc.returncode == 0, proc.stderr
    pairs = [(ref, out)] + ([(ref.with_name("ref.encoder.pt"), out.with_name("killed.encoder.pt"))]
                            if encoder == "trained" else [])
    for a, b in ((load_checkpoint(x), load_checkpoint(y)) for x, y in pairs):
        assert b["complete"] is True and a["model"].keys() == b["model"].keys()
        for k in a["model"]:
            assert torch.equal(a["model"][k], b["model"][k]), k


# ----------------------------------------------------------------------------- 2. provenance, each edge
def test_features_refuses_a_head_checkpoint(w):
    out = w["root"] / "f-head.zarr"
    one_line_error(sfcli_here("features", "--ingest", w["ingest"], "--encoder", str(w["fusion"]), "--out", str(out),
                         "--device", "cpu"), "expected 'encoder'", "sfcli train --stage encoder")
    assert not out.exists()


def test_costvolume_refuses_features_of_another_encoder(w):
    other = load_checkpoint(w["encoder"])
    other["fingerprint"] = "another-encoder"
    save_checkpoint(w["root"] / "other-encoder.pt", other)
    out = w["root"] / "cv-other.zarr"
    one_line_error(sfcli_here("costvolume", "--frames", "2", "--features", w["features"], "--ingest", w["ingest"],
                         "--encoder", str(w["root"] / "other-encoder.pt"), "--out", str(out), "--device", "cpu"),
                   "encoder fingerprint", "sfcli features")
    assert not out.exists()


def test_costvolume_refuses_features_of_another_ingest(w):
    out = w["root"] / "cv-i2.zarr"
    one_line_error(sfcli_here("costvolume", "--frames", "2", "--features", w["features"], "--ingest", w["ingest2"],
                         "--encoder", str(w["encoder"]), "--out", str(out), "--device", "cpu"),
                   "ingest fingerprint", "sfcli features")
    assert not out.exists()


def test_train_refuses_a_costvolume_of_another_ingest(w):
    out = w["root"] / "head-i2.pt"
    one_line_error(sfcli_here("train", "--costvolume", w["cv"], "--ingest", w["ingest2"], "--out", str(out),
                         "-c", str(w["config"]), "--device", "cpu"), "another ingest", "sfcli costvolume")
    assert not out.exists()


def test_eval_refuses_a_costvolume_with_other_frames(w):
    out = w["root"] / "eval-t1"
    one_line_error(sfcli_here("eval", "--costvolume", w["cv1"], "--ingest", w["ingest"], "--fusion", str(w["fusion"]),
                         "--out", str(out), "--split", "synth_val", "--device", "cpu"),
                   "2 history frames", "sfcli costvolume --frames 2")
    assert not (out / "metrics_summary.json").exists()


def test_eval_every_logs_held_out_scores_and_draws_them(w, tmp_path):
    """``--eval-every 1`` on both phases: one held-out record per step, the last one equal to ``sfcli eval``."""
    enc, head = tmp_path / "enc.pt", tmp_path / "head.pt"
    base = ["--ingest", w["ingest"], "-c", str(w["config"]), "--device", "cpu", "-q", "--eval-every", "1"]
    assert sfcli("train", "--stage", "encoder", "--out", str(enc), *base, "--set", "train_encoder.steps=2",
                 "--set", "train_encoder.checkpoint_every=100").returncode == 0
    assert sfcli("train", "--costvolume", w["cv"], "--out", str(head), *base).returncode == 0
    for ckpt, steps in ((enc, 2), (head, w["cfg"].train_fusion.steps)):
        log = [json.loads(x) for x in ckpt.with_name(ckpt.stem + ".log.jsonl").read_text().splitlines()]
        evals = [r for r in log if "eval" in r]
        assert [r["step"] for r in evals] == list(range(1, steps + 1))
        assert {"mean_ap", "nd_score", "trans_err", "vel_err"} <= set(evals[-1]["eval"])
        assert cv2.imread(str(ckpt.with_name(ckpt.stem + ".loss.png"))).shape[1] == 1120  # losses + held-out panels
    proc = sfcli("eval", "--costvolume", w["cv"], "--ingest", w["ingest"], "--fusion", str(head), "--out",
                 str(tmp_path / "eval"), "--device", "cpu", "-q")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "eval" / "metrics_summary.json").read_text())
    assert (evals[-1]["eval"]["mean_ap"], evals[-1]["eval"]["nd_score"]) == (summary["mean_ap"], summary["nd_score"])


# ----------------------------------------------------------------------------- 3. hostile input
def test_bad_flags_are_usage_errors(w):
    for args in (["costvolume", "--frames", "abc"], ["features", "--no-such-flag"], ["eval", "--device"]):
        proc = sfcli_here(*args)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    one_line_error(sfcli_here("train", "--stage", "decoder"), "--stage", "'decoder' is not one of 'encoder', 'fusion'")


@pytest.mark.parametrize("text, needle", [("[train_fusion]\nstepz = 3\n", "stepz"),
                                         ("[train_fusion]\nsteps = 'many'\n", "steps"),
                                          ("[train\n", "bad.toml")])
def test_bad_train_config_is_one_line_and_writes_nothing(w, text, needle):
    bad = w["root"] / "bad.toml"
    bad.write_text(text)
    out = w["root"] / "head-bad.pt"
    one_line_error(sfcli_here("train", "--costvolume", w["cv"], "--ingest", w["ingest"], "--out", str(out), "-c",
                              str(bad), "--device", "cpu"), needle)
    assert not out.exists()


def test_missing_upstream_stores(w):
    missing = str(w["root"] / "absent.zarr")
    one_line_error(sfcli_here("features", "--ingest", missing, "--encoder", str(w["encoder"]), "--out",
                         str(w["root"] / "f-missing.zarr"), "--device", "cpu"), missing, "sfcli ingest")
    one_line_error(sfcli_here("costvolume", "--frames", "2", "--features", missing, "--ingest", w["ingest"],
                              "--encoder", str(w["encoder"]), "--out", str(w["root"] / "cv-missing.zarr"), "--device",
                              "cpu"),
                   missing, "sfcli features")
    one_line_error(sfcli_here("eval", "--costvolume", missing, "--ingest", w["ingest"], "--fusion", str(w["fusion"]),
                         "--out", str(w["root"] / "eval-missing"), "--device", "cpu"), missing, "sfcli costvolume")
    one_line_error(sfcli_here("features", "--ingest", w["ingest"], "--encoder", str(w["root"] / "absent.pt"), "--out",
                         str(w["root"] / "f-missing.zarr"), "--device", "cpu"), "absent.pt")
    assert not (w["root"] / "f-missing.zarr").exists()


def test_truncated_feature_chunk_is_refused_naming_the_store(w):
    bad = w["root"] / "features-truncated.zarr"
    shutil.copytree(w["features"], bad)
    chunk = sorted((bad / "frames" / "context" / "c").rglob("*"))
    chunk = next(f for f in chunk if f.is_file())
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    one_line_error(sfcli_here("costvolume", "--frames", "2", "--features", str(bad), "--ingest", w["ingest"],
                         "--encoder", str(w["encoder"]), "--out", str(w["root"] / "cv-trunc.zarr"), "-q",
                         "--device", "cpu"), "features-truncated.zarr/frames/context", "unreadable", "sfcli features")
    assert stores.state(str(w["root"] / "cv-trunc.zarr")) is not True


class Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_checkpoints_with_pickled_objects_are_refused(w):
    evil = w["root"] / "evil.pt"
    evil.write_bytes(pickle.dumps({"stage": "encoder", "complete": True, "x": Evil()}))
    r = w["root"]
    for args in (["features", "--ingest", w["ingest"], "--encoder", str(evil), "--out", str(r / "f-evil.zarr")],
                 ["costvolume", "--frames", "2", "--features", w["features"], "--ingest", w["ingest"],
                  "--encoder", str(evil), "--out", str(r / "cv-evil.zarr")],
                 ["train", "--costvolume", w["cv"], "--ingest", w["ingest"], "--init", str(evil), "-c",
                  str(w["config"]), "--out", str(r / "head-evil.pt")],
                 ["eval", "--costvolume", w["cv"], "--ingest", w["ingest"], "--fusion", str(evil),
                  "--out", str(r / "eval-evil")]):
        proc = sfcli_here(*args, "--device", "cpu")
        one_line_error(proc, "weights-only")
        assert "pwned" not in proc.stdout + proc.stderr
    assert not (r / "f-evil.zarr").exists() and not (r / "cv-evil.zarr").exists()
    assert not (r / "head-evil.pt").exists() and not (r / "eval-evil" / "metrics_summary.json").exists()


def test_negative_frames_is_refused(w):
    out = w["root"] / "cv-neg.zarr"
    one_line_error(sfcli_here("costvolume", "--frames", "-1", "--features", w["features"], "--ingest", w["ingest"],
                         "--encoder", str(w["encoder"]), "--out", str(out), "--device", "cpu"), "--frames -1")
    assert not out.exists()


def test_scenes_of_one_frame_run_through_every_stage(w, tmp_path):
    """A one-keyframe scene is valid nuScenes-format data, not an error: stereo matches the frame against itself
    and every history slot holds the frame itself at age 0."""
    cfg = dataclasses.replace(w["cfg"], synth=dataclasses.replace(w["cfg"].synth, keyframes=1))
    config = tmp_path / "one.toml"
    config.write_text(config_to_toml(cfg))
    p = {k: str(tmp_path / v) for k, v in (("data", "data"), ("ingest", "ingest.zarr"), ("encoder", "encoder.pt"),
                                            ("features", "features.zarr"), ("cv", "cv.zarr"), ("head", "head.pt"),
                                            ("eval", "eval"))}
    for args in (["synth", p["data"], "--config", str(config)],
                 ["ingest", p["data"], "--out", p["ingest"], "--config", str(config)],
                 ["train", "--stage", "encoder", "--ingest", p["ingest"], "--out", p["encoder"], "--config",
                  str(config), "--device", "cpu"],
                 ["features", "--ingest", p["ingest"], "--encoder", p["encoder"], "--out", p["features"],
                  "--device", "cpu"],
                 ["costvolume", "--frames", "2", "--features", p["features"], "--ingest", p["ingest"],
                  "--encoder", p["encoder"], "--out", p["cv"], "--device", "cpu"],
                 ["train", "--costvolume", p["cv"], "--ingest", p["ingest"], "--out", p["head"], "--config",
                  str(config), "--device", "cpu"],
                 ["eval", "--costvolume", p["cv"], "--ingest", p["ingest"], "--fusion", p["head"], "--out",
                  p["eval"], "--device", "cpu"]):
        proc = sfcli(*args, "-q")
        assert proc.returncode == 0, (args[0], proc.stderr)
    cv = stores.open_store(p["cv"])
    assert cv["history"][:].tolist() == [0, 0] and not cv["ages"][:].any()
    grid = BevGrid(**cv.attrs["grid"])
    volume = np.stack([HistoryReader(cv, grid).volume(row).numpy() for row in range(2)])  # the frames layout
    for slot in (1, 2):  # the frame itself, through the identity warp (float16)
        np.testing.assert_allclose(volume[:, slot], volume[:, 0], atol=2e-3)
    assert (Path(p["eval"]) / "metrics_summary.json").is_file()


def test_nothing_written_was_damaged(w):
    """Runs last in this module: every fixture output is still complete and loads."""
    for key in ("ingest", "ingest2", "features", "cv", "cv1"):
        assert stores.state(w[key]) is True, key
    for key in ("encoder", "fusion"):
        assert load_checkpoint(w[key])["complete"] is True
