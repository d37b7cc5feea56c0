"""The history store's module on hand-made stores: the plan of a tiny ingest store, the writer's arrays per layout,
and a store written under the shared layout's former name ("frames") read, resumed and fingerprinted as before.
The stage's stores against brute force, resume and shards: tests/stages/test_costvolume.py."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from conftest import TINY_TOML
from pipelines.core import stores
from pipelines.core.config import load_config, replace_section
from pipelines.core.contract import StageError
from pipelines.core.geometry import make_transform, yaw_to_quat
from pipelines.data import history_store as hs

FRAMES = 2


@pytest.fixture(scope="module")
def cfg():
    cfg = load_config(TINY_TOML)
    cfg = replace_section(cfg, "model", context_channels=4)
    return replace_section(cfg, "grid", x_min=-6.4, x_max=6.4, y_min=-6.4, y_max=6.4, cell=0.8)


@pytest.fixture(scope="module")
def ingest(tmp_path_factory) -> zarr.Group:
    """Two scenes of 3 and 2 keyframes, 0.5 s apart, the ego driving 1 m a keyframe and turning."""
    g = stores.create_store(tmp_path_factory.mktemp("hs") / "ingest.zarr", "ingest", {}, {})
    n = 5
    poses = np.stack([make_transform(np.array([float(i), 0.0, 0.0]), yaw_to_quat(np.array(0.1 * i))) for i in range(n)])
    stores.put(g, "samples/scene_start", np.array([True, False, False, True, False]))
    stores.put(g, "samples/timestamp", np.arange(n, dtype=np.int64) * 500_000)
    stores.put(g, "samples/lidar_ego2global", poses)
    return g


def written(path: Path, cfg, plan: hs.HistoryPlan, layout: str) -> zarr.Group:
    """A complete history store of ``layout`` whose maps / volumes are their row number."""
    group = hs.create_history_store(str(path), FRAMES, cfg, {"features": {}}, plan, layout)
    name = "volume" if layout == "dense" else "maps"
    for row in range(len(plan.history)):
        hs.write_row(group, name, row, np.full(group[name].shape[1:], row, np.float16))
    hs.finalize_history_store(str(path))
    return stores.open_store(str(path))


def test_the_plan_never_mixes_scenes(ingest) -> None:
    plan = hs.make_history_plan(ingest, FRAMES)
    assert plan.frames == FRAMES and plan.slots.tolist() == [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 3, 3], [4, 3, 3]]
    assert plan.history.tolist() == [0, 1, 2, 0, 1] and plan.transforms.shape == (5, FRAMES, 4, 4)
    np.testing.assert_allclose(plan.ages[2], [0.0, 0.5, 1.0])


@pytest.mark.parametrize("layout", hs.LAYOUTS)
def test_the_writer_holds_the_arrays_of_its_layout(ingest, cfg, tmp_path, layout: str) -> None:
    g = written(tmp_path / "cv.zarr", cfg, hs.make_history_plan(ingest, FRAMES), layout)
    assert g.attrs["layout"] == layout and hs.store_layout(g) == layout and g.attrs["complete"] is True
    assert ("volume" in g) == (layout == "dense") and ("slots" in g) == (layout == "shared")
    assert hs.HistoryReader(g, cfg.grid).volume(2).shape == (FRAMES + 1, 4, cfg.grid.ny, cfg.grid.nx)


def test_a_store_written_as_frames_is_read_resumed_and_fingerprinted_as_shared(ingest, cfg, tmp_path) -> None:
    plan = hs.make_history_plan(ingest, FRAMES)
    new = written(tmp_path / "new.zarr", cfg, plan, "shared")
    written(tmp_path / "old.zarr", cfg, plan, "shared")
    stores.open_store(str(tmp_path / "old.zarr"), "r+").attrs["layout"] = "frames"   # as written before the rename
    old = stores.open_store(str(tmp_path / "old.zarr"))
    before = hs.finalize_history_store(str(tmp_path / "old.zarr"))
    assert hs.store_layout(old) == "shared" and hs.HistoryReader(old, cfg.grid).layout == "shared"
    for row in range(5):
        assert torch.equal(hs.HistoryReader(old, cfg.grid).volume(row), hs.HistoryReader(new, cfg.grid).volume(row))
    assert hs.reopen_history_store(str(tmp_path / "old.zarr"), FRAMES, cfg, {"features": {}}, "shared") is not None
    with pytest.raises(StageError, match="layout differs"):
        hs.reopen_history_store(str(tmp_path / "old.zarr"), FRAMES, cfg, {"features": {}}, "dense")
    assert stores.open_store(str(tmp_path / "old.zarr")).attrs["layout"] == "frames"   # the stored name is kept
    assert hs.finalize_history_store(str(tmp_path / "old.zarr")) == before != new.attrs["fingerprint"]


def random_store(path: Path, cfg, plan: hs.HistoryPlan, layout: str) -> zarr.Group:
    """A complete history store of ``layout`` holding seeded random maps (volumes)."""
    group = hs.create_history_store(str(path), FRAMES, cfg, {"features": {}}, plan, layout)
    name = "volume" if layout == "dense" else "maps"
    rng = np.random.default_rng(0)
    for row in range(len(plan.history)):
        hs.write_row(group, name, row, rng.random(group[name].shape[1:]).astype(np.float16))
    hs.finalize_history_store(str(path))
    return stores.open_store(str(path))


FLIP_X = np.diag([-1.0, 1.0, 1.0, 1.0])   # an exact permutation of the grid's cells: no interpolation either way


@pytest.mark.parametrize("layout", hs.LAYOUTS)
def test_the_end_to_end_history_is_the_volume_s_previous_slots_moved_by_the_augmentation(ingest, cfg, tmp_path,
                                                                                         layout: str) -> None:
    """``previous(row, bda)``: with the identity, the volume's slots 1..T; with a flip, those slots flipped (the
    shared layout composes the flip into each slot's one warp, the dense one resamples the stored slots)."""
    from pipelines.data.augment import augment_bev

    g = random_store(tmp_path / "cv.zarr", cfg, hs.make_history_plan(ingest, FRAMES), layout)
    reader = hs.HistoryReader(g, cfg.grid)
    for row in range(5):
        slots = reader.volume(row)[1:].float()                          # T x C x H x W
        same, flipped = reader.previous(row, np.eye(4)), reader.previous(row, FLIP_X)
        assert same.shape == (FRAMES, 4, cfg.grid.ny, cfg.grid.nx) and same.dtype == torch.float32
        assert torch.equal(same, slots)                                  # both round their warps to float16
        torch.testing.assert_close(flipped, augment_bev(slots, FLIP_X, cfg.grid), atol=1e-3, rtol=0)
        assert not torch.allclose(flipped, same)


def ramp_store(path: Path, cfg, plan: hs.HistoryPlan) -> zarr.Group:
    """A complete shared-layout store whose every map is the same linear ramp over the grid (bilinear sampling
    reproduces a linear function exactly, so one warp and two warps agree away from the borders)."""
    group = hs.create_history_store(str(path), FRAMES, cfg, {"features": {}}, plan, "shared")
    x, y = np.moveaxis(cfg.grid.centres(), -1, 0)  # H x W each, metres
    ramp = np.stack([0.1 * x + 0.05 * y + 1.0, -0.05 * x + 0.1 * y + 1.0] * 2).astype(np.float16)  # C x H x W
    for row in range(len(plan.history)):
        hs.write_row(group, "maps", row, ramp)
    hs.finalize_history_store(str(path))
    return stores.open_store(str(path))


def test_the_augmentation_is_composed_after_the_warp(ingest, cfg, tmp_path) -> None:
    """A rotation + scale ``bda`` on rows whose ego moved and turned: the one composed warp equals warping into the
    row's frame and then augmenting (on a linear map, in the grid's interior), and differs from the wrong order."""
    from pipelines.data.augment import augment_bev, bev_augment_matrix

    g = ramp_store(tmp_path / "ramp.zarr", cfg, hs.make_history_plan(ingest, FRAMES))
    reader, bda = hs.HistoryReader(g, cfg.grid), bev_augment_matrix(False, True, np.deg2rad(12.0), 1.05)
    inner = (slice(None), slice(None), slice(5, -5), slice(5, -5))
    for row in (2, 4):
        want = augment_bev(reader.volume(row)[1:].float(), bda, cfg.grid)[inner]
        got = reader.previous(row, bda)[inner]
        torch.testing.assert_close(got, want, atol=5e-3, rtol=0)
        swapped = hs.HistoryReader(g, cfg.grid)
        swapped._transforms = np.linalg.inv(bda) @ swapped._transforms @ bda   # the augmentation on the wrong side
        assert (swapped.previous(row, bda)[inner] - want).abs().max() > 0.02
