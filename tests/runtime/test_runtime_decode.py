"""The runtime's numpy decode against sfcli's torch decode (its oracle) on random maps dense with peaks, both NMS
kinds, with and without the 3 x 3 peak filter; and its submission records against sfcli's."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import zarr

from pipelines.core.config import DecodeConfig
from pipelines.core.geometry import BevGrid, make_transform
from pipelines.core.vocabulary import (
    DEFAULT_ATTRIBUTE,
    DETECTION_CLASSES,
    MOVING_ATTRIBUTE,
    MOVING_SPEED,
    TASK_GROUPS,
)
from pipelines.evaluation.decode import decode
from pipelines.evaluation.heldout import predictions_to_boxes
from pipelines.evaluation.submission import submission_dict
from sfcli_runtime import decode as rt
from sfcli_runtime.geometry import Grid

GRID = BevGrid(x_min=-25.6, x_max=25.6, y_min=-25.6, y_max=25.6, cell=1.6)


def random_maps(seed: int) -> list[dict[str, np.ndarray]]:
    """Per task ``[1, n, 32, 32]`` maps: heatmap logits around the threshold (hundreds of overlapping boxes)."""
    g = np.random.default_rng(seed)
    maps = []
    for task in TASK_GROUPS:
        m = {"heatmap": g.normal(-1.5, 1.0, (1, len(task), 32, 32))}
        m.update({name: g.normal(0, 0.5, (1, n, 32, 32)) for name, n in rt.CODE_MAPS})
        maps.append({k: v.astype(np.float32) for k, v in m.items()})
    return maps


def settings(cfg: DecodeConfig) -> rt.DecodeSettings:
    return rt.DecodeSettings(TASK_GROUPS, DETECTION_CLASSES, **dataclasses.asdict(cfg))


@pytest.mark.parametrize("max_pool", [False, True])
def test_the_numpy_decode_keeps_the_torch_decode_s_boxes(max_pool):
    cfg = DecodeConfig(max_pool=max_pool)
    maps = random_maps(int(max_pool))
    ours = rt.decode(maps, Grid.of(dataclasses.asdict(GRID)), settings(cfg))
    theirs = decode([{k: torch.from_numpy(v) for k, v in m.items()} for m in maps], GRID, cfg)[0]
    assert len(ours["score"]) == len(theirs["score"]) > 100
    assert np.array_equal(ours["label"], theirs["label"].numpy())
    for key in ("center", "size", "yaw", "velocity", "score"):
        assert np.allclose(ours[key], theirs[key].numpy(), rtol=0, atol=1e-6), key


def test_maps_with_nothing_above_the_threshold_decode_to_no_box_and_no_record():
    maps = random_maps(4)
    for m in maps:
        m["heatmap"][:] = -9.0
    boxes = rt.decode(maps, Grid.of(dataclasses.asdict(GRID)), settings(DecodeConfig()))
    assert all(len(v) == 0 for v in boxes.values())
    attributes = rt.Attributes(MOVING_SPEED, DEFAULT_ATTRIBUTE, MOVING_ATTRIBUTE)
    assert rt.submission_records(boxes, np.eye(4), "tok", DETECTION_CLASSES, attributes) == []


def test_maps_with_one_box_above_the_threshold_decode_to_it():
    maps = random_maps(3)
    for m in maps:
        m["heatmap"][:] = -9.0
    m = maps[0]["heatmap"]
    m[0, 0, 5, 5] = 3.0  # one box in all
    boxes = rt.decode(maps, Grid.of(dataclasses.asdict(GRID)), settings(DecodeConfig()))
    assert len(boxes["score"]) == 1 and boxes["label"][0] == DETECTION_CLASSES.index("car")


def test_the_submission_records_are_sfcli_s():
    maps = random_maps(2)
    boxes = rt.decode(maps, Grid.of(dataclasses.asdict(GRID)), settings(DecodeConfig()))
    e2g = make_transform([300.0, 1200.0, 1.0], [np.cos(1.1), 0.0, 0.0, np.sin(1.1)])
    attributes = rt.Attributes(MOVING_SPEED, DEFAULT_ATTRIBUTE, MOVING_ATTRIBUTE)
    ours = rt.submission_records(boxes, e2g, "tok", DETECTION_CLASSES, attributes)
    store = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
    store.create_array("samples/token", data=np.array(["tok"], dtype=np.dtypes.StringDType()))
    store.create_array("samples/lidar_ego2global", data=e2g[None])
    theirs = submission_dict(predictions_to_boxes([boxes], store, np.array([0])))["results"]["tok"]
    assert len(ours) == len(theirs) > 50
    for a, b in zip(ours, theirs):
        assert a.keys() == b.keys()
        assert all(a[k] == b[k] for k in ("sample_token", "detection_name", "attribute_name", "detection_score"))
        assert all(np.allclose(a[k], b[k], rtol=0, atol=1e-9) for k in ("translation", "size", "rotation", "velocity"))
