"""The renderer: chamfered parts against a ray-marching oracle, and world 3's front and back of a car told apart
in the rendered image whichever side the sun is on."""
import numpy as np
import pytest

from oracles import one_car_world
from pipelines.core.geometry import box_corners
from pipelines.data.rig import load_rig
from pipelines.synth import render
from pipelines.synth.shapes import chamfer_planes

FLOOR = 8.0   # 8-bit levels: mean |RGB front - RGB back| over the car's window, at every distance and sun


def _march(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """The naive oracle: the first of 20000 steps along each ray ``[P, 3]`` inside box and half-spaces."""
    t = np.linspace(0.0, 20.0, 20001)
    p = o + t[:, None, None] * d[None]                                        # S x P x 3
    inside = ((p >= lo) & (p <= hi)).all(-1)
    for pl in planes:
        inside &= p @ pl[:3] <= pl[3]
    first = np.where(inside.any(0), t[np.argmax(inside, 0)], np.inf)
    return np.where(first > render.NEAR, first, np.inf)


def test_chamfered_part_hits_match_a_ray_marching_oracle():
    rng = np.random.default_rng(0)
    lo, hi = np.array([[-2.0, -0.9, 0.0]]), np.array([[2.0, 0.9, 1.4]])
    planes = chamfer_planes(lo, hi, np.array([[[0.3, 0.8], [0.1, 0.4]]]))
    o = np.array([6.0, 1.0, 2.5])
    target = rng.uniform(lo[0] - 0.3, hi[0] + 0.3, (400, 3))
    d = target - o
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    t, _ = render._hit_thing(o.astype(np.float32), d, lo.astype(np.float32), hi.astype(np.float32),
                             planes.astype(np.float32)[None].reshape(1, 2, 4))
    want = _march(o, d.astype(np.float64), lo[0], hi[0], planes[0])
    assert np.isfinite(want).sum() > 100 and (np.isfinite(t) == np.isfinite(want)).mean() > 0.99
    both = np.isfinite(t) & np.isfinite(want)
    np.testing.assert_allclose(t[both], want[both], atol=2e-3)
    box_only, _ = render._hit_thing(o.astype(np.float32), d, lo.astype(np.float32), hi.astype(np.float32))
    assert (t[both] > box_only[both] + 0.01).sum() > 20                # rays enter the slope behind the box's face


def _window_crops(world_version: int, distance: float, sun_azimuth: float) -> tuple[np.ndarray, np.ndarray]:
    cam = load_rig(0.2).camera("CAM_FRONT")
    crops = []
    for front in (True, False):
        world, centre, size, yaw = one_car_world(world_version, distance=distance, front=front,
                                                 sun_azimuth=sun_azimuth)
        _, cam2global = render.camera_pose(world, cam, 0.0)
        win = render.camera_windows(box_corners(centre[None], size[None], np.array([yaw])),
                                    np.linalg.inv(cam2global), cam)[0]
        crops.append(render.render_camera(world, cam, 0.0)["image"][win[0]:win[1], win[2]:win[3]].astype(np.float32))
    return crops[0], crops[1]


@pytest.mark.parametrize("sun_azimuth", [0.0, np.pi])
def test_world_3_cars_front_and_back_differ_in_the_image(sun_azimuth):
    """One car end on in CAM_FRONT at the demo's image scale: in world 3 its front and its back differ by at least
    FLOOR levels on average at 10, 20 and 30 m, sun behind it or behind the camera; world 2's painted lamps do
    not, from 20 m on. The red of its tail lamps does not fade when the sun lights the other end."""
    for distance in (10.0, 20.0, 30.0):
        front, back = _window_crops(3, distance, sun_azimuth)
        assert front.shape == back.shape and front.shape[0] >= 10
        assert np.abs(front - back).mean() >= FLOOR, distance
        red = back[..., 0] - back[..., 1:].max(-1)
        assert red.max() > 150, distance                       # emitted: bright red whichever way the sun shines
    for distance in (20.0, 30.0):
        front, back = _window_crops(2, distance, sun_azimuth)
        assert np.abs(front - back).mean() < FLOOR, distance
