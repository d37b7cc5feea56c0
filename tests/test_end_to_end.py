"""The whole pipeline on the tiny world: the head overfits two short scenes (train = eval) to mAP >= 0.3.

It fails if any stage is broken: synth -> ingest -> train --stage encoder -> features -> costvolume -> train -> eval.
"""
import dataclasses
import json

import pytest
from typer.testing import CliRunner

from conftest import TINY_TOML, small_sizes
from pipelines.core.config import load_config
from pipelines.core.contract import StageRun
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth
from pipelines.stages.train import train_encoder, train_fusion
from sfcli.cli import app


# Not the shared tiny pipeline: a learnability check needs its own config (no augmentation, train = eval, long runs).
@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> dict:
    # Overfitting: no augmentation, both scenes for training and evaluation, enough steps for phase 1 to make the BEV
    # features informative and for the head to memorise the scenes, on small_sizes (2.3x faster than tiny.toml's).
    # Measured: 40 + 120 steps give mAP 0.65 (40 + 160: 0.56; 24 + 120 only 0.34).
    base = small_sizes(load_config(TINY_TOML))
    cfg = dataclasses.replace(
        base, synth=dataclasses.replace(base.synth, val_scenes=0),  # both scenes in synth_train: train = eval
        data=dataclasses.replace(base.data, flip=False, rotate_deg=0.0, resize_jitter=(0.0, 0.0),
                                       bev_flip=False, bev_rotate_deg=0.0, bev_scale=(1.0, 1.0)),
        train_encoder=dataclasses.replace(base.train_encoder, steps=40, lr=3e-3, checkpoint_every=1000),
        train_fusion=dataclasses.replace(base.train_fusion, steps=120, batch_size=2, lr=4e-3, checkpoint_every=1000))
    w = tmp_path_factory.mktemp("e2e")
    q = dict(quiet=True)
    synth(w / "data", cfg, preview=False, overwrite=False, resume=False, run=StageRun("synth", **q))
    ingest(w / "data", version=None, split=None, out=str(w / "ingest.zarr"), cfg=cfg, overwrite=False, resume=False,
           run=StageRun("ingest", **q))
    train_encoder(str(w / "ingest.zarr"), w / "encoder.pt", cfg, split=None, overwrite=False, resume=False,
                  device="cpu", run=StageRun("t", **q))
    features(str(w / "ingest.zarr"), w / "encoder.pt", str(w / "features.zarr"), report=False, overwrite=False,
             resume=False, device="cpu",
                    run=StageRun("f", **q))
    costvolume(str(w / "features.zarr"), str(w / "ingest.zarr"), w / "encoder.pt", 2, str(w / "cv.zarr"),
                      overwrite=False, resume=False, device="cpu", run=StageRun("cv", **q))
    train_split = cfg.synth.train_split
    train_fusion(str(w / "cv.zarr"), str(w / "ingest.zarr"), w / "head.pt", init=w / "encoder.pt", cfg=cfg,
               split=train_split,
                      overwrite=False, resume=False, device="cpu", run=StageRun("train", **q))
    result = evaluate(str(w / "ingest.zarr"), w / "eval", split=train_split, costvolume_url=str(w / "cv.zarr"),
                      checkpoint=w / "head.pt",
                             submission=None, device="cpu", run=StageRun("eval", **q))
    return {"dir": w, "result": result, "cfg": cfg}


def test_head_overfits_two_short_scenes(pipeline):
    summary = json.loads((pipeline["dir"] / "eval" / "metrics_summary.json").read_text())
    assert summary["mean_ap"] >= 0.3, summary["mean_ap"]
    assert 0 < summary["nd_score"] <= 1


def test_eval_writes_the_submission_and_pictures(pipeline):
    out = pipeline["dir"] / "eval"
    sub = json.loads((out / "results_nusc.json").read_text())
    assert sub["meta"]["use_camera"] is True and len(sub["results"]) == 2 * pipeline["cfg"].synth.keyframes
    assert any(p.suffix == ".png" for p in (out / "plots").iterdir())
    assert any(p.suffix == ".png" for p in (out / "renders").iterdir())


def test_eval_refuses_to_replace_and_scores_its_own_submission_the_same(pipeline):
    from pipelines.core.contract import StageError

    w, split = pipeline["dir"], pipeline["cfg"].synth.train_split
    with pytest.raises(StageError, match="--overwrite"):
        evaluate(str(w / "ingest.zarr"), w / "eval", split=split, costvolume_url=str(w / "cv.zarr"),
                 checkpoint=w / "head.pt", submission=None, device="cpu",
                        run=StageRun("eval", quiet=True))
    evaluate(str(w / "ingest.zarr"), w / "again", split=split, costvolume_url=None, checkpoint=None,
             submission=w / "eval" / "results_nusc.json", device="cpu",
                    run=StageRun("eval", quiet=True))
    first = json.loads((w / "eval" / "metrics_summary.json").read_text())
    again = json.loads((w / "again" / "metrics_summary.json").read_text())
    assert again["mean_ap"] == pytest.approx(first["mean_ap"], abs=1e-9)
    assert again["nd_score"] == pytest.approx(first["nd_score"], abs=1e-9)


@pytest.mark.slow
def test_the_stages_chain_by_their_defaults_in_an_empty_folder(tmp_path, monkeypatch):
    """Each command with no flag but the config finds the previous stage's default output under work/ (the CLI run
    in process, in an empty working directory)."""
    monkeypatch.chdir(tmp_path)
    tiny = ["-c", str(TINY_TOML)]
    steps = [["synth", "work/data", *tiny, "--scenes", "2"], ["ingest", "work/data", *tiny],
             ["train", "--stage", "encoder", *tiny], ["features"], ["costvolume"], ["train", *tiny], ["eval"]]
    for args in steps:
        result = CliRunner().invoke(app, ["-q", *args])
        assert result.exit_code == 0, (args, result.output[-2000:])
    work = tmp_path / "work"
    assert {p.name for p in work.iterdir()} >= {"data", "ingest.zarr", "encoder.pt", "features.zarr",
                                                "costvolume-16.zarr", "fusion.pt", "eval"}
    assert json.loads((work / "eval" / "metrics_summary.json").read_text())["mean_ap"] >= 0.0
