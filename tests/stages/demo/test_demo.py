"""``sfcli demo --dataroot D --table-version v1.0-mini``: the demo's chain on a nuScenes copy (here the synthetic world
written under v1.0-mini with the official mini scene names and no splits.json, as the real one): ingest of D, phase
1 on mini_train, phase 2, eval on mini_val; a dataroot without that version is refused naming what it has. The
demo runs under ``--budget``: its phases take the steps the budget chose, and are the fixed runs of those steps."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from typer.testing import CliRunner

from conftest import one_line_error
from pipelines.core import stores
from pipelines.core.config import config_to_toml
from pipelines.core.contract import StageError, StageRun
from pipelines.data.splits import official_splits
from pipelines.stages import demo as demo_stage
from pipelines.stages.demo import budget
from pipelines.stages.synth import synth
from pipelines.synth.writer import check_official_version
from sfcli.cli import app

demo_stage_frame, budget_probe = demo_stage.frame_seconds, budget.probe  # the real ones, before any patch


@pytest.fixture(scope="module")
def mini(tiny_world, tmp_path_factory):
    """tiny.toml's world (2 scenes) written as v1.0-mini, and the config to run the demo on it."""
    cfg = tiny_world.cfg
    cfg = dataclasses.replace(cfg, synth=dataclasses.replace(cfg.synth, version="v1.0-mini", train_split="mini_train",
                                                             val_split="mini_val"))
    root = tmp_path_factory.mktemp("mini")
    synth(root / "nuscenes", cfg, preview=False, overwrite=False, resume=False, run=StageRun("synth", True))
    (root / "mini.toml").write_text(config_to_toml(cfg))
    return root


def test_the_world_is_written_as_the_real_mini_version(mini):
    tables = mini / "nuscenes" / "v1.0-mini"
    names = [s["name"] for s in json.loads((tables / "scene.json").read_text())]
    lists = official_splits()
    assert names == [lists["mini_train"][0], lists["mini_val"][0]]  # scene-0061, scene-0103
    assert not (tables / "splits.json").exists()  # the official lists apply, as on the real copy


@pytest.fixture(scope="module")
def mini_demo(mini):
    """``sfcli demo --dataroot`` on the mini copy under ``--budget 10m``, its probes real but their timings set (2 s a
    step, 0.01 s a features frame), phase 1's real step set to 2 s too, and the time left set (82.6 s before phase 1
    and after it, 55 s before phase 2), so that phase 1 gets 3 of its recipe's 4 steps, is then resumed to 6 more
    (its constant schedule: 58.6 s left after the 24 s margin, less ~45.6 s for the rest, is 6 steps of 2 s), and
    phase 2 gets 1 of its 2 (pipelines/stages/demo/budget.py's arithmetic: 12 steps of set-up a phase); the CLI's result
    and the probes' names and real timings."""
    left, probed = {"s": 82.6}, []

    def probe(train, cfg, section, scratch):
        real = budget_probe(train, cfg, section, scratch)
        probed.append((section, real))
        left["s"] = 55.0 if section == "train_fusion" else left["s"]
        return 2.0

    def frame(*args, **kwargs):
        probed.append(("features", demo_stage_frame(*args, **kwargs)))
        return 0.01

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(budget, "probe", probe)
        mp.setattr(budget, "MIN_STEPS", 1)
        mp.setattr(demo_stage, "probe_step_seconds", lambda log, batch: 2.0)   # phase 1's real step
        mp.setattr(budget.Budget, "left", lambda self: left["s"])
        mp.setattr(demo_stage, "frame_seconds", frame)
        result = CliRunner().invoke(app, ["demo", str(mini / "work"), "--dataroot", str(mini / "nuscenes"),
                                          "--table-version", "v1.0-mini", "-c", str(mini / "mini.toml"), "--quiet",
                                          "--budget", "10m"])
    return result, probed


def test_demo_runs_on_the_mini_copy(mini, mini_demo):
    result, _ = mini_demo
    assert result.exit_code == 0, result.output
    work = mini / "work"
    ingest = stores.open_store(str(work / "ingest.zarr"))
    assert list(ingest.attrs["splits"]) == ["mini_train", "mini_val"]
    assert not (work / "data").exists()  # nothing rendered
    summary = json.loads((work / "eval" / "metrics_summary.json").read_text())
    assert 0.0 <= summary["nd_score"] <= 1.0
    assert (work / "fusion.pt").is_file() and (work / "encoder.pt").is_file()


def test_a_budgeted_demo_runs_the_steps_it_chose(mini, mini_demo):
    result, probed = mini_demo
    assert [name for name, _ in probed] == ["train_encoder", "features", "train_fusion"]
    assert all(seconds > 0 for _, seconds in probed)  # each probe ran the real stage and timed it
    work = mini / "work"
    kept = json.loads((work / "budget.json").read_text())
    phase1, phase2 = kept["train_encoder"], kept["train_fusion"]
    assert (phase1["steps"], phase1["extended_from"], phase2["steps"]) == (9, 3, 1)
    assert (kept["train_encoder"]["recipe_steps"], kept["train_fusion"]["recipe_steps"]) == (4, 2)
    assert kept["train_encoder"]["frame_s"] == 0.01 and kept["wall"]["this_run_s"] > 0
    assert torch.load(work / "encoder.pt", weights_only=False)["step"] == 9
    assert not (work / "encoder.pt.resume").exists()
    logged = [json.loads(line)["step"] for line in (work / "encoder.log.jsonl").read_text().splitlines()]
    assert logged == sorted(logged) and logged[-1] == 9   # one log: the first 3 steps, then the resumed 6
    assert torch.load(work / "fusion.pt", weights_only=False)["step"] == 1
    assert not (work / ".budget-probe").exists()


def test_a_budgeted_phase_is_the_fixed_run_of_its_printed_steps(mini, mini_demo, tmp_path):
    work = mini / "work"
    flags = json.loads((work / "budget.json").read_text())["train_encoder"]["set"].split()
    result = CliRunner().invoke(app, ["train", "--stage", "encoder", "--ingest", str(work / "ingest.zarr"), "--out",
                                      str(tmp_path / "by-hand.pt"), "-c", str(mini / "mini.toml"), "--device", "cpu",
                                      "--quiet", *flags])
    assert result.exit_code == 0, result.output
    demo_ckpt = torch.load(work / "encoder.pt", weights_only=False)
    by_hand = torch.load(tmp_path / "by-hand.pt", weights_only=False)
    assert demo_ckpt["fingerprint"] == by_hand["fingerprint"]
    assert all(torch.equal(v, by_hand["model"][k]) for k, v in demo_ckpt["model"].items())


def test_a_rerun_reuses_the_budgets_choices(mini, mini_demo):
    result = CliRunner().invoke(app, ["demo", str(mini / "work"), "--dataroot", str(mini / "nuscenes"),
                                      "--table-version", "v1.0-mini", "-c", str(mini / "mini.toml"), "--budget", "10m"])
    assert result.exit_code == 0, result.output
    assert "complete, reusing it" in result.output and "probe" not in result.output


def test_a_dataroot_without_the_version_is_refused_naming_what_it_has(mini, tmp_path):
    result = CliRunner().invoke(app, ["demo", str(tmp_path / "work"), "--dataroot", str(mini / "nuscenes"),
                                      "--table-version", "v1.0-trainval", "-c", str(mini / "mini.toml")])
    one_line_error(result, "v1.0-trainval", "it has: v1.0-mini")
    assert not (tmp_path / "work").exists()


def test_a_mini_world_with_other_split_names_is_refused(tiny_world):
    cfg = dataclasses.replace(tiny_world.cfg.synth, version="v1.0-mini")
    with pytest.raises(StageError, match=r"train_split = 'synth_train': version v1\.0-mini .* 'mini_train'"):
        check_official_version(cfg)
