"""Test-only oracles and helpers: closed forms, re-renders and index maps the tests check the package against
(imported as ``from oracles import ...``; pytest puts ``tests/`` on the path)."""
from __future__ import annotations

import dataclasses

import numpy as np

from pipelines.core.config import SynthConfig
from pipelines.core.geometry import BevGrid
from pipelines.data.rig import load_rig
from pipelines.synth.layout import Thing
from pipelines.synth.preview import BEV_SIZE, TILE
from pipelines.synth.render import render_camera
from pipelines.synth.world import build_scenery, build_world, scene_time, sensor_timestamps


def closed_form_potential(u: np.ndarray, depth: np.ndarray, *, focal: float, cx: float, tx: float, tz: float,
                          theta: float = 0.0, frames: float = 1.0) -> np.ndarray:
    """The paper's eq. 3 (time form with ``frames`` = t): ``|dx_b/dd_a|`` ``[...]`` for image-A columns ``u``.

    ``f t̄ t cos(a) |sin(a - (theta + b))| / (d cos(a - theta) + t_z t cos(a))^2`` with ``tan a = (u - c_x) / f``,
    ``t̄ = |(t_x, t_z)|`` and ``tan b = t_x / t_z``: B is A rotated by ``theta`` about y and translated by
    ``(t_x, 0, t_z)`` per frame (the paper's ``Rt_{A->B}``). The oracle of :mod:`pipelines.analysis.localization`'s
    numeric potential.
    """
    alpha = np.arctan2(np.asarray(u, dtype=np.float64) - cx, focal)
    tbar, beta = np.hypot(tx, tz), np.arctan2(tx, tz)
    num = focal * tbar * frames * np.cos(alpha) * np.abs(np.sin(alpha - (theta + beta)))
    return num / (np.asarray(depth, dtype=np.float64) * np.cos(alpha - theta) + tz * frames * np.cos(alpha)) ** 2


def render_depth(cfg: SynthConfig, scene: int, frame: int, camera: str) -> np.ndarray:
    """The depth map (H x W float32 camera depth in metres, inf for sky) that ``camera`` saw at keyframe
    ``frame`` of scene ``scene`` of the dataset generated from ``cfg`` (the world is rebuilt from the seed)."""
    world = build_world(cfg, scene)
    cam = load_rig(cfg.image_scale).camera(camera)
    t = scene_time(scene, sensor_timestamps(scene, frame, cam.time_offset, 0)[0])
    return render_camera(world, cam, t, with_image=False)["depth"]


def preview_size() -> tuple[int, int]:
    """(width, height) of the contact sheet."""
    return 3 * TILE[0] + BEV_SIZE, 2 * TILE[1]


def cell_index(grid: BevGrid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Metres ``[..., 2]`` -> the integer (row, col) ``[...]`` of ``grid``'s cell holding each point, and an
    inside-grid mask ``[...]``."""
    uv = np.floor(grid.to_cell(xy)).astype(np.int64)
    col, row = uv[..., 0], uv[..., 1]
    inside = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny)
    return row, col, inside


def one_car_world(world: int, *, distance: float, front: bool, sun_azimuth: float, image_scale: float = 0.2):
    """Scene 0 of the default world with everything but one parked car removed: the car stands ``distance`` m
    ahead of the ego's CAM_FRONT, end on, its front towards the camera if ``front``; the sun 35 deg up at
    ``sun_azimuth`` from the ego's heading (0: behind the car, lighting its far end). Returns the world, the car's
    box (centre ``[3]``, size ``[3]``, yaw)."""
    base = build_world(SynthConfig(world=world, image_scale=image_scale), 0)
    xy, yaw = base.ego_pose(np.array([0.0]))
    ahead = np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    size = np.array([1.9, 4.6, 1.7])
    car = Thing(template="car", category="vehicle.car", size=size, role="parked",
                xy=xy[0] + ahead * (distance + 1.7), yaw=float(yaw[0] + (np.pi if front else 0.0)))
    el, az = np.deg2rad(35.0), yaw[0] + sun_azimuth
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    world_ = dataclasses.replace(base, things=[car], scenery=build_scenery([car], np.random.default_rng(0), world),
                                 sun=sun, _colour=None)
    return world_, np.array([*car.xy, size[2] / 2]), size, car.yaw
