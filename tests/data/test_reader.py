"""Training GT keeps only boxes some LiDAR or radar point falls in (the reference's ``valid_flag``); held-out data
keeps them all (the metric drops them itself)."""
from __future__ import annotations

import dataclasses

import numpy as np

from pipelines.core import stores
from pipelines.data.pairs import PairDataset
from pipelines.data.reader import IngestReader
from pipelines.model.encoder import STRIDE


def test_seen_only_keeps_the_boxes_with_points(tiny_world):
    reader, store = IngestReader(tiny_world.ingest), stores.open_store(tiny_world.ingest)
    off = stores.ragged_offsets(store, "boxes/center")
    points = np.asarray(store["boxes/num_pts/values"][:])
    assert (points == 0).any() and (points > 0).any()  # the tiny world has both
    for row in range(reader.num_samples):
        every, seen = reader.boxes(row), reader.boxes(row, seen_only=True)
        mask = points[off[row]:off[row + 1]] > 0
        assert all(np.array_equal(seen[k], every[k][mask]) for k in every)


def test_training_pairs_use_seen_boxes_and_held_out_pairs_every_box(tiny_world):
    reader = IngestReader(tiny_world.ingest)
    data = tiny_world.cfg.data
    no_aug = dataclasses.replace(data, flip=False, bev_flip=False, rotate_deg=0.0, bev_rotate_deg=0.0,
                                 bev_scale=(1.0, 1.0), resize_jitter=(0.0, 0.0))
    rows = np.arange(reader.num_samples)
    counts = {}
    for name, cfg, train in (("train", no_aug, True), ("all", dataclasses.replace(no_aug, seen_boxes_only=False), True),
                             ("held-out", no_aug, False)):
        ds = PairDataset(reader, rows, cfg, STRIDE, train=train)
        counts[name] = sum(len(ds[(i, 0)]["boxes"]["label"]) for i in range(len(ds)))
    seen = sum(len(reader.boxes(r, seen_only=True)["label"]) for r in rows)
    assert counts["train"] == seen < counts["all"] == counts["held-out"]
