"""The long-term history (:mod:`pipelines.data.history`): the ego-motion warp against a numpy oracle, the schedule,
the stored warps, and the volume assembled from slot maps against a ring buffer."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import bilinear_reference
from oracles import cell_index
from pipelines.core.geometry import BevGrid, apply_transform, invert_transform, make_transform, yaw_to_quat
from pipelines.data import history as hist


def pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    return make_transform([x, y, 0.0], yaw_to_quat(np.radians(yaw_deg)))


# ----------------------------------------------------------------------------- warping
@pytest.mark.parametrize("motion", [(8.0, -3.2, 0.0), (0.0, 0.0, 25.0), (6.0, 2.5, -30.0)],
                         ids=["translation", "rotation", "both"])
def test_warp_puts_a_world_point_where_the_current_frame_sees_it(motion) -> None:
    grid = BevGrid()
    e_prev = pose(310.0, -42.0, 70.0)
    e_curr = e_prev @ pose(*motion)
    row, col = 41, 90                                         # the bright cell of the previous map
    centre = grid.to_metres(np.array([col + 0.5, row + 0.5]))
    world = apply_transform(e_prev, [centre[0], centre[1], 0.0])
    prev = torch.zeros(1, 3, grid.ny, grid.nx)
    prev[0, :, row, col] = 1.0

    def peak(m: np.ndarray) -> np.ndarray:
        out = hist.warp_bev(prev, m[None], grid)[0, 1]
        return np.array(np.unravel_index(int(out.argmax()), out.shape)) if out.max() > 0.2 else np.array([1e9, 1e9])

    seen = apply_transform(invert_transform(e_curr), world)[:2]
    r, c, inside = cell_index(grid, seen)
    assert inside
    assert np.abs(peak(hist.prev_from_curr(e_prev, e_curr)) - [r, c]).max() <= 1
    assert np.abs(peak(hist.prev_from_curr(e_curr, e_prev)) - [r, c]).max() > 4   # the wrong way round


def test_warp_equals_bilinear_sampling_and_identity_is_exact() -> None:
    grid = BevGrid(-12.8, 12.8, -9.6, 9.6, 0.8)                   # non-square: 24 rows x 32 columns
    gen = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 4, grid.ny, grid.nx, generator=gen)
    ms = np.stack([pose(1.3, -0.7, 12.0), pose(-2.1, 0.4, -40.0)])
    got = hist.warp_bev(maps, ms, grid).numpy()
    for b in range(2):
        np.testing.assert_allclose(got[b], bilinear_reference(maps[b].numpy(), ms[b], grid), atol=1e-4)
    ident = hist.warp_bev(maps, np.stack([np.eye(4)] * 2), grid)
    np.testing.assert_allclose(ident.numpy(), maps.numpy(), atol=1e-5)


# ----------------------------------------------------------------------------- the schedule
def test_schedule_of_short_and_long_scenes() -> None:
    start = np.zeros(11, bool)
    start[[0, 1, 4]] = True                                     # scenes of 1, 3 and 7 rows
    slots = hist.history_slots(start, 4)
    assert slots[0].tolist() == [0] * 5
    assert slots[3].tolist() == [3, 2, 1, 1, 1]
    assert slots[6].tolist() == [6, 5, 4, 4, 4]
    assert slots[10].tolist() == [10, 9, 8, 7, 6]
    assert hist.history_counts(start, 4).tolist() == [0, 0, 1, 2, 0, 1, 2, 3, 4, 4, 4]
    t = np.arange(11, dtype=np.int64) * 500_000 + 10**15
    ages = hist.slot_ages(t, slots)
    np.testing.assert_allclose(ages[3], [0, 0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(ages[10], [0, 0.5, 1.0, 1.5, 2.0])
    assert hist.history_slots(start, 0).tolist() == [[r] for r in range(11)]




def test_stored_warps_are_each_slots_pose_change() -> None:
    start = np.zeros(7, bool)
    start[[0, 3]] = True
    ego = np.stack([pose(2.0 * r, 0.3 * r, 4.0 * r) for r in range(7)])
    slots = hist.history_slots(start, 3)
    got = hist.slot_transforms(ego, slots)
    assert got.shape == (7, 3, 4, 4) and got.dtype == np.float64
    for r in range(7):
        for j in range(3):
            np.testing.assert_allclose(got[r, j], hist.prev_from_curr(ego[slots[r, j + 1]], ego[r]), atol=1e-12)
    np.testing.assert_allclose(got[3], np.eye(4)[None].repeat(3, 0), atol=1e-12)   # a scene start: itself


@pytest.mark.parametrize("history", [0, 2, 4])
def test_volume_from_slot_maps_equals_the_ring_and_warps_each_map_once(history: int) -> None:
    grid, frames = BevGrid(-6.4, 6.4, -6.4, 6.4, 0.8), 4
    gen = torch.Generator().manual_seed(history)
    ring = list(torch.randn(history + 1, 3, grid.ny, grid.nx, generator=gen).unbind(0))  # oldest .. current
    transforms = np.stack([pose(-1.1 * j, 0.2 * j, -3.0 * j) for j in range(1, frames + 1)])
    vol = hist.assemble_volume(ring, history, frames, transforms, grid)
    assert vol.shape == (frames + 1, 3, grid.ny, grid.nx) and vol.dtype == torch.float16
    n = max(history, 1)
    slot_maps = [ring[-1 - min(j, history)] for j in range(n + 1)]
    assert torch.equal(hist.assemble_slots(slot_maps, history, frames, transforms, grid), vol)
    assert torch.equal(vol[0], ring[-1].half())
    for j in range(1, n + 1):
        want = bilinear_reference(ring[-1 - min(j, history)].half().double().numpy(), transforms[j - 1], grid)
        np.testing.assert_allclose(vol[j].double().numpy(), want, atol=2e-3)
    assert all(torch.equal(vol[j], vol[n]) for j in range(n + 1, frames + 1))     # the scene's first frame repeats
    assert torch.equal(hist.assemble_slots(slot_maps[:1], 0, 0, transforms, grid), ring[-1].half()[None])


def test_maps_enter_rounded_to_float16() -> None:
    grid = BevGrid(-6.4, 6.4, -6.4, 6.4, 0.8)
    maps = list(torch.randn(3, 2, grid.ny, grid.nx, generator=torch.Generator().manual_seed(1)).unbind(0))
    transforms = np.stack([pose(-1.0, 0.5, 7.0), pose(-2.0, 1.0, 14.0)])
    full = hist.assemble_slots(maps, 2, 2, transforms, grid)
    assert torch.equal(full, hist.assemble_slots([m.half() for m in maps], 2, 2, transforms, grid))


def test_affine_coords_are_affine_grid_s():
    """The warp's sampling grid as one matmul: torch's own affine_grid values, bit for bit."""
    import torch.nn.functional as F

    from pipelines.data.history import affine_coords

    theta = torch.randn(4, 2, 3, generator=torch.Generator().manual_seed(0))
    for h, w in ((64, 64), (5, 7)):
        assert torch.equal(affine_coords(theta, (h, w)), F.affine_grid(theta, [4, 1, h, w], align_corners=False))
