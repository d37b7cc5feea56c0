"""CBGS: the class-balanced item list of a training split (mmdetection3d's CBGSDataset) and both phases on it."""
from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pytest
import torch
import zarr

from conftest import one_line_error, sfcli
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.config import config_to_toml
from pipelines.core.contract import StageError, StageRun
from pipelines.data.cbgs import (
    balanced_items,
    balanced_length,
    class_sets,
    draw_counts,
    require_boxes,
    store_class_sets,
)
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import IngestReader
from pipelines.data.splits import split_rows
from pipelines.model.encoder import STRIDE
from pipelines.stages.train import train_encoder, train_fusion

# 7 samples, 4 classes; per sample its boxes' labels and whether each has points (counts with seen_only)
BOXES = [
    ([0, 1, 0, 2], [1, 1, 1, 0]),   # 0: seen {0, 1}, all {0, 1, 2}; class 0 twice
    ([1, 0], [1, 1]),               # 1: {0, 1}
    ([2, 0, 1], [1, 1, 1]),         # 2: {0, 1, 2}
    ([0, 1, 1], [1, 1, 1]),         # 3: {0, 1}
    ([0, 1, 2, 2], [1, 1, 1, 1]),   # 4: {0, 1, 2}
    ([], []),                       # 5: no boxes
    ([3], [0]),                     # 6: seen {}, all {3}
]
LABELS = np.array([x for labels, _ in BOXES for x in labels], np.int8)
SEEN = np.array([x for _, seen in BOXES for x in seen], bool)
OFFSETS = np.cumsum([0] + [len(labels) for labels, _ in BOXES])


def test_class_sets_are_the_unique_classes_of_the_boxes_that_count():
    seen = class_sets(LABELS, OFFSETS, SEEN, num_classes=4)
    assert seen.tolist() == [[True, True, False, False], [True, True, False, False], [True, True, True, False],
                             [True, True, False, False], [True, True, True, False], [False] * 4, [False] * 4]
    every = class_sets(LABELS, OFFSETS, np.ones(len(LABELS), bool), num_classes=4)
    assert every.sum(0).tolist() == [5, 5, 3, 1] and every[0, 2] and every[6].tolist() == [False] * 3 + [True]


def test_draw_counts_are_the_references_truncated_ratios():
    seen = class_sets(LABELS, OFFSETS, SEEN, num_classes=4)
    # n = 5, 5, 2 of D = 12 over the 3 classes present: n * ((1/3) / (n/12)) = 3.9999999999999996, ..., 4.0 -> 3, 3, 4
    assert draw_counts(seen).tolist() == [3, 3, 4, 0] and balanced_length(seen) == 10
    every = class_sets(LABELS, OFFSETS, np.ones(len(LABELS), bool), num_classes=4)
    # n = 5, 5, 3, 1 of D = 14 over 4 classes: 14 / 4 = 3.5 each -> 3 (a class in one sample is drawn 3 times)
    assert draw_counts(every).tolist() == [3, 3, 3, 3] and balanced_length(every) == 12


def test_the_balanced_list_draws_each_class_from_its_samples_per_seed_and_epoch():
    seen = class_sets(LABELS, OFFSETS, SEEN, num_classes=4)
    a = balanced_items(seen, 0, 0)
    assert a.dtype == np.int64 and len(a) == 10
    assert set(a[:3]) <= {0, 1, 2, 3, 4} and set(a[6:]) <= {2, 4}       # class 0 first ... class 2 last
    assert not set(a.tolist()) & {5, 6}                                  # samples without a counted box: never
    assert np.array_equal(a, balanced_items(seen, 0, 0))
    others = [balanced_items(seen, s, e) for s, e in ((1, 0), (0, 1), (0, 2))]
    assert all(len(o) == 10 and not np.array_equal(o, a) for o in others)
    assert balanced_items(np.zeros((3, 4), bool), 0, 0).tolist() == []


def test_on_a_larger_split_every_class_is_about_equally_frequent():
    rng = np.random.default_rng(7)
    has = rng.random((2000, 10)) < np.linspace(0.9, 0.02, 10)          # car-like classes common, the last rare
    drawn = balanced_items(has, 0, 0)
    per_class = has[drawn].sum(0)                                        # entries holding each class
    assert (per_class >= draw_counts(has)).all() and len(drawn) == balanced_length(has)
    assert abs(len(drawn) - has.sum()) <= 10                             # about D: a class draws about D / K
    assert has.sum(0).max() / has.sum(0).min() > 30 and per_class.max() / per_class.min() < 10


def test_a_split_without_boxes_is_refused_in_one_line():
    with pytest.raises(StageError) as e:
        require_boxes(np.zeros((4, 10), bool), "mini_train", seen_only=True)
    text = str(e.value)
    assert "\n" not in text and "[data] cbgs = true" in text and "'mini_train' (4 samples)" in text
    assert "GT boxes with LiDAR or radar points" in text and "cbgs = false" in text
    with pytest.raises(StageError, match="has no GT boxes to balance"):
        require_boxes(np.zeros((4, 10), bool), "test", seen_only=False)


# ----------------------------------------------------------------------------- the stages
def test_the_store_class_sets_are_each_rows_training_gt_classes(tiny_world):
    reader, store = IngestReader(tiny_world.ingest), stores.open_store(tiny_world.ingest)
    rows = split_rows(store, None, "train")
    for seen in (True, False):
        has = store_class_sets(reader, rows, seen_only=seen)
        want = [sorted(set(reader.boxes(int(r), seen_only=seen)["label"].tolist())) for r in rows]
        assert [np.flatnonzero(h).tolist() for h in has] == want


class Recorder(StageRun):
    """A quiet StageRun that keeps what the stage says."""

    def __init__(self) -> None:
        super().__init__("train", quiet=True)
        self.said: list[str] = []

    def say(self, message: str) -> None:
        self.said.append(message)


def _cbgs(cfg, section: str, epochs: float):
    t = dataclasses.replace(getattr(cfg, section), epochs=epochs, checkpoint_every=1000)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, cbgs=True), **{section: t})


def test_phase_1_counts_its_epochs_in_the_balanced_length(tiny_world, tmp_path):
    store = stores.open_store(tiny_world.ingest)
    n = balanced_length(store_class_sets(IngestReader(tiny_world.ingest), split_rows(store, None, "train"),
                                         seen_only=True))
    cfg = _cbgs(tiny_world.cfg, "train_encoder", 1.5 / n)                 # batch 1: 2 steps (4 samples: 1)
    run = Recorder()
    train_encoder(tiny_world.ingest, tmp_path / "e.pt", cfg, split=None, overwrite=False, resume=False,
                  device="cpu", run=run)
    assert load_checkpoint(tmp_path / "e.pt")["step"] == math.ceil(1.5) == 2 and n > 6
    assert any(f"(class-balanced: {n} an epoch)" in line for line in run.said)


def test_phase_2_trains_on_the_balanced_list(tiny_pipeline, tmp_path):
    store = stores.open_store(tiny_pipeline.ingest)
    n = balanced_length(store_class_sets(IngestReader(tiny_pipeline.ingest), split_rows(store, None, "train"),
                                         seen_only=True))
    cfg = _cbgs(tiny_pipeline.cfg, "train_fusion", 1.5 / n)                      # batch 1: 2 steps
    train_fusion(tiny_pipeline.cv, tiny_pipeline.ingest, tmp_path / "f.pt", init=None, cfg=cfg, split=None,
                 overwrite=False, resume=False, device="cpu", run=StageRun("t", quiet=True))
    assert load_checkpoint(tmp_path / "f.pt")["step"] == 2


def test_cbgs_on_a_split_without_seen_boxes_is_refused_in_one_line(tiny_world, tmp_path):
    ingest = tmp_path / "ingest.zarr"
    shutil.copytree(tiny_world.ingest, ingest)
    pts = zarr.open_array(str(ingest / "boxes" / "num_pts" / "values"), mode="r+")
    pts[:] = np.zeros(pts.shape, pts.dtype)                              # no box has points: nothing seen
    cfg = tmp_path / "cbgs.toml"
    cfg.write_text(config_to_toml(tiny_world.cfg))
    result = sfcli("train", "--stage", "encoder", "--ingest", str(ingest), "--out", str(tmp_path / "e.pt"), "-c",
                   str(cfg), "--set", "data.cbgs=true", "--device", "cpu")
    one_line_error(result, "[data] cbgs = true", "has no GT boxes with LiDAR or radar points")
    assert not (tmp_path / "e.pt").exists() and not (tmp_path / "e.pt.resume").exists()


def test_a_repeat_in_the_balanced_list_gets_its_own_augmentation(tiny_world):
    """The trainer keys a repeat ``(index, epoch, copy)``: the same sample, drawn a fresh image and BEV augmentation
    (as the reference's CBGSDataset re-augments every copy); the first copy keeps the plain key's draw."""
    rows = split_rows(stores.open_store(tiny_world.ingest), None, "train")
    ds = PairDataset(IngestReader(tiny_world.ingest), rows, tiny_world.cfg.data, STRIDE, train=True, seed=3)
    first, again, repeat = ds[(0, 1)], ds[(0, 1)], ds[(0, 1, 1)]
    assert torch.equal(first["ida"], again["ida"]) and torch.equal(first["cam2bev"], again["cam2bev"])
    assert not torch.equal(first["ida"], repeat["ida"]) or not torch.equal(first["cam2bev"], repeat["cam2bev"])
