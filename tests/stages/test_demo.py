"""``sfcli demo --dataroot D --version v1.0-mini``: the demo's chain on a nuScenes copy (here the synthetic world
written under v1.0-mini with the official mini scene names and no splits.json, as the real one): ingest of D, phase
1 on mini_train, phase 2, eval on mini_val; a dataroot without that version is refused naming what it has."""
from __future__ import annotations

import dataclasses
import json

import pytest
from typer.testing import CliRunner

from conftest import one_line_error
from pipelines.core import stores
from pipelines.core.config import config_to_toml
from pipelines.core.contract import StageError, StageRun
from pipelines.data.tables import official_splits
from pipelines.stages.synth import synth
from pipelines.synth.writer import check_official_version
from sfcli.cli import app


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


def test_demo_runs_on_the_mini_copy(mini):
    work = mini / "work"
    result = CliRunner().invoke(app, ["demo", str(work), "--dataroot", str(mini / "nuscenes"), "--version",
                                      "v1.0-mini", "-c", str(mini / "mini.toml"), "--quiet"])
    assert result.exit_code == 0, result.output
    ingest = stores.open_store(str(work / "ingest.zarr"))
    assert list(ingest.attrs["splits"]) == ["mini_train", "mini_val"]
    assert not (work / "data").exists()  # nothing rendered
    summary = json.loads((work / "eval" / "metrics_summary.json").read_text())
    assert 0.0 <= summary["nd_score"] <= 1.0
    assert (work / "fusion.pt").is_file() and (work / "encoder.pt").is_file()


def test_a_dataroot_without_the_version_is_refused_naming_what_it_has(mini, tmp_path):
    result = CliRunner().invoke(app, ["demo", str(tmp_path / "work"), "--dataroot", str(mini / "nuscenes"),
                                      "--version", "v1.0-trainval", "-c", str(mini / "mini.toml")])
    one_line_error(result, "v1.0-trainval", "it has: v1.0-mini")
    assert not (tmp_path / "work").exists()


def test_a_mini_world_with_other_split_names_is_refused(tiny_world):
    cfg = dataclasses.replace(tiny_world.cfg.synth, version="v1.0-mini")
    with pytest.raises(StageError, match=r"train_split = 'synth_train': version v1\.0-mini .* 'mini_train'"):
        check_official_version(cfg)
