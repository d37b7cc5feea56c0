"""The embedded official nuScenes scene lists equal the devkit's, and load_dataset / select_scenes use them."""
from __future__ import annotations

import importlib.util
import json
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO
from pipelines.core.contract import StageError
from pipelines.data.splits import official_splits
from pipelines.data.tables import TABLE_NAMES, load_dataset, select_scenes


def _load_tool(name: str):
    """A maintainer's script of ``tools/`` as a module (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_splits = _load_tool("make_splits")

FIVE = ("mini_train", "mini_val", "test", "train", "val")
OFFICIAL = official_splits()
TRAIN, VAL, TEST = OFFICIAL["train"], OFFICIAL["val"], OFFICIAL["test"]


def write_tables(root: Path, version: str, names: list[str]) -> Path:
    """A minimal dataroot: ``scene.json`` with ``names``, the other 12 tables empty (enough for load_dataset)."""
    folder = root / version
    folder.mkdir(parents=True)
    for table in TABLE_NAMES:
        records = [{"token": f"s{i}", "name": n} for i, n in enumerate(names)] if table == "scene" else []
        (folder / f"{table}.json").write_text(json.dumps(records))
    return root


# ----------------------------------------------------------------------------- the embedded file
def test_embedded_file_equals_devkit() -> None:
    from nuscenes.utils.splits import (
        create_splits_scenes,  # the devkit: a test-time dependency only
    )

    devkit = create_splits_scenes()
    data = json.loads((files("pipelines.data") / "nuscenes_splits.json").read_text())
    assert list(data) == list(FIVE)
    assert data == {k: devkit[k] for k in FIVE}
    assert OFFICIAL == {k: tuple(devkit[k]) for k in FIVE}


def test_generator_reproduces_the_file(tmp_path: Path) -> None:
    assert make_splits.main([str(tmp_path / "s.json")]) == 0
    packaged = (files("pipelines.data") / "nuscenes_splits.json").read_text()
    assert (tmp_path / "s.json").read_text() == packaged


def test_counts_and_disjoint() -> None:
    assert {k: len(v) for k, v in OFFICIAL.items()} == {"mini_train": 8, "mini_val": 2, "test": 150,
                                                        "train": 700, "val": 150}
    assert all(len(set(v)) == len(v) for v in OFFICIAL.values())
    assert not set(TRAIN) & set(VAL) and not set(TRAIN) & set(TEST) and not set(VAL) & set(TEST)
    assert len(set(TRAIN) | set(VAL) | set(TEST)) == 1000
    assert set(OFFICIAL["mini_train"]) | set(OFFICIAL["mini_val"]) <= set(TRAIN) | set(VAL)


# ----------------------------------------------------------------------------- load_dataset / select_scenes
def test_trainval_gets_train_and_val(tmp_path: Path) -> None:
    names = [VAL[3], TRAIN[10], "scene-9999", TRAIN[2], TEST[0], VAL[0]]
    ds = load_dataset(write_tables(tmp_path, "v1.0-trainval", names), "v1.0-trainval")
    assert ds.splits == {"train": (TRAIN[2], TRAIN[10]), "val": (VAL[0], VAL[3])}
    assert ds.splits_source == "official v1.0-trainval lists"
    rows, idx = select_scenes(ds, None)
    assert rows.tolist() == [0, 1, 2, 3, 4, 5] and idx.tolist() == [1, 0, -1, 0, -1, 1]
    rows, idx = select_scenes(ds, "val")
    assert rows.tolist() == [0, 5] and idx.tolist() == [1, 1]
    rows, idx = select_scenes(ds, "train")
    assert rows.tolist() == [1, 3] and idx.tolist() == [0, 0]


def test_empty_split_is_dropped(tmp_path: Path) -> None:
    ds = load_dataset(write_tables(tmp_path, "v1.0-trainval", [TRAIN[0], TRAIN[1]]), "v1.0-trainval")
    assert ds.splits == {"train": (TRAIN[0], TRAIN[1])}
    with pytest.raises(StageError, match=r"--split 'val'.*available: train$"):
        select_scenes(ds, "val")


def test_test_version_gets_test(tmp_path: Path) -> None:
    ds = load_dataset(write_tables(tmp_path, "v1.0-test", [TEST[5], TRAIN[0], TEST[1]]), "v1.0-test")
    assert ds.splits == {"test": (TEST[1], TEST[5])} and ds.splits_source == "official v1.0-test lists"
    rows, idx = select_scenes(ds, "test")
    assert rows.tolist() == [0, 2] and idx.tolist() == [0, 0]


def test_mini_gets_mini_lists(tmp_path: Path) -> None:
    ds = load_dataset(write_tables(tmp_path, "v1.0-mini", ["scene-0103", "scene-0061", "scene-0553"]), "v1.0-mini")
    assert ds.splits == {"mini_train": ("scene-0061", "scene-0553"), "mini_val": ("scene-0103",)}
    assert ds.splits_source == "official v1.0-mini lists"


@pytest.mark.parametrize("version, source", [
    ("v1.0-trainval", "all scenes (none in the official v1.0-trainval lists)"),
    ("v1.0-synth", "all scenes (no splits.json)"),
])
def test_all_when_no_official_split_applies(tmp_path: Path, version: str, source: str) -> None:
    names = ["scene-9998", "scene-9999"] if version == "v1.0-trainval" else [TRAIN[0], VAL[0]]
    ds = load_dataset(write_tables(tmp_path, version, names), version)
    assert ds.splits == {"all": tuple(names)} and ds.splits_source == source
    assert select_scenes(ds, None)[1].tolist() == [0, 0]


@pytest.mark.parametrize("where", ["version", "root"])
def test_splits_json_overrides(tmp_path: Path, where: str) -> None:
    root = write_tables(tmp_path, "v1.0-trainval", [TRAIN[0], VAL[0], TRAIN[1]])
    path = root / "v1.0-trainval" / "splits.json" if where == "version" else root / "splits.json"
    path.write_text(json.dumps({"b": [VAL[0], "scene-9999"], "a": [TRAIN[1]], "c": ["scene-9999"]}))
    ds = load_dataset(root, "v1.0-trainval")
    assert ds.splits == {"b": (VAL[0],), "a": (TRAIN[1],), "c": ()}  # absent names ignored, empty split kept
    assert ds.splits_source == str(path)
    rows, idx = select_scenes(ds, None)
    assert rows.tolist() == [0, 1, 2] and idx.tolist() == [-1, 0, 1]
    assert np.array_equal(select_scenes(ds, "a")[0], [2])
