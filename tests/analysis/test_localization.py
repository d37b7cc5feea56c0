"""Localization potential (pipelines/analysis/potential.py): the analytic derivative against the paper's closed form
(eq. 3 and its time form), against a per-point finite-difference loop, the straight-motion model on the embedded
rig, and the real-motion centre displacements against a per-point loop."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import project_points
from oracles import closed_form_potential
from pipelines.analysis import localization as pot
from pipelines.core.geometry import invert_transform, make_transform
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.rig import load_rig

K = np.array([[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]])


def paper_rt(theta: float, tx: float, tz: float) -> np.ndarray:
    """The paper's ``Rt_{A->B}``: rotation by theta in the xz plane, translation (tx, 0, tz)."""
    r = np.array([[np.cos(theta), 0, -np.sin(theta)], [0, 1, 0], [np.sin(theta), 0, np.cos(theta)]])
    return make_transform(np.array([tx, 0.0, tz]), r)


def rig_arrays() -> tuple[np.ndarray, np.ndarray]:
    """Embedded rig (1600 x 900): sensor2ego ``[6, 4, 4]`` and intrinsics ``[6, 3, 3]``."""
    cams = load_rig(1.0).cameras
    return np.stack([c.sensor2ego for c in cams]), np.stack([c.intrinsic for c in cams])


def random_transform(rng: np.random.Generator, scale: float = 3.0) -> np.ndarray:
    """A random rigid transform with a rotation of at most ~0.5 rad."""
    q = np.r_[1.0, rng.normal(0, 0.25, 3)]
    return make_transform(rng.normal(0, scale, 3), q / np.linalg.norm(q))


# ----------------------------------------------------------------------------- the closed form
@pytest.mark.parametrize("tx, tz", [(0.05, 3.19), (-2.64, 1.79), (3.01, -1.05), (-0.02, -3.19)])
def test_time_form_at_theta_zero(tx: float, tz: float) -> None:
    """x part of the derivative == eq. 3's time form for every column, depth and k (theta = 0), on any row."""
    u, d, k = np.meshgrid(np.linspace(0, 1599, 41), np.linspace(10, 60, 11), np.arange(1, 17), indexing="ij")
    rays = pot.pixel_rays(K, np.stack([u, np.full(u.shape, 123.0)], -1))
    m = make_transform(np.stack([tx * k, 0 * k, tz * k], -1), np.broadcast_to(np.eye(3), k.shape + (3, 3)))
    _, z, duv = pot.depth_derivative(m, K, rays, d)
    want = closed_form_potential(u, d, focal=1000.0, cx=800.0, tx=tx, tz=tz, frames=k)
    ok = z > 0.5
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.abs(duv[..., 0])[ok], want[ok], rtol=1e-9, atol=1e-12)


def test_norm_equals_closed_form_on_principal_row() -> None:
    """On the principal row with no vertical motion the image-y part vanishes: the potential is eq. 3 itself."""
    u = np.linspace(0, 1599, 101)
    rays = pot.principal_row_rays(K, u)
    got = pot.potential(paper_rt(0.0, 0.3, 2.0), K, rays, np.full(len(u), 25.0))
    np.testing.assert_allclose(got, closed_form_potential(u, 25.0, focal=1000.0, cx=800.0, tx=0.3, tz=2.0),
                               rtol=1e-9)


@pytest.mark.parametrize("theta", [-0.4, 0.15, 0.6])
def test_eq3_with_rotation(theta: float) -> None:
    """Eq. 3 holds for a rotation about y too (the x part; theta as in the paper's Rt_{A->B})."""
    u, d = np.meshgrid(np.linspace(0, 1599, 33), np.linspace(5, 60, 12), indexing="ij")
    rays = pot.pixel_rays(K, np.stack([u, np.full(u.shape, 700.0)], -1))
    _, z, duv = pot.depth_derivative(paper_rt(theta, 0.4, 2.5), K, rays, d)
    want = closed_form_potential(u, d, focal=1000.0, cx=800.0, tx=0.4, tz=2.5, theta=theta)
    np.testing.assert_allclose(np.abs(duv[..., 0])[z > 0.5], want[z > 0.5], rtol=1e-9)


# ----------------------------------------------------------------------------- general case vs a per-point loop
def loop_potential(m: np.ndarray, k: np.ndarray, uv: np.ndarray, d: float, hw: tuple[int, int],
                   h: float = 1e-4) -> float:
    """Oracle: central finite difference of the projection of one pixel, plain Python per point."""
    ray = np.linalg.solve(k, np.array([uv[0], uv[1], 1.0]))

    def proj(depth: float) -> tuple[np.ndarray, float]:
        q = m[:3, :3] @ (depth * ray) + m[:3, 3]
        w = k @ q
        return w[:2] / w[2], q[2]

    (lo, _), (mid, z), (hi, _) = proj(d - h), proj(d), proj(d + h)
    if z <= pot.MIN_DEPTH or not (-0.5 <= mid[0] < hw[1] - 0.5 and -0.5 <= mid[1] < hw[0] - 0.5):
        return float("nan")
    return float(np.linalg.norm(hi - lo) / (2 * h))


def test_vectorised_equals_finite_difference_loop() -> None:
    """Random rigid motions, intrinsics, pixels and depths: one vectorised call == the per-point oracle."""
    rng = np.random.default_rng(0)
    n = 300
    ms = np.stack([random_transform(rng, 1.0) for _ in range(n)])
    ks = np.stack([np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]) for f, cx, cy in
                   zip(rng.uniform(300, 1300, n), rng.uniform(300, 900, n), rng.uniform(200, 500, n))])
    uv = np.stack([rng.uniform(0, 1600, n), rng.uniform(0, 900, n)], -1)
    d = rng.uniform(2, 60, n)
    got = pot.potential(ms, ks, pot.pixel_rays(ks, uv), d, image_hw=np.array([900, 1600]))
    want = np.array([loop_potential(ms[i], ks[i], uv[i], d[i], (900, 1600)) for i in range(n)])
    assert np.isnan(got).sum() == np.isnan(want).sum() and 0 < np.isnan(want).sum() < 0.7 * n
    np.testing.assert_allclose(got, want, rtol=1e-5, equal_nan=True)


def test_invalid_projections_are_nan() -> None:
    """Behind the past camera or outside its image: no potential."""
    rays = pot.principal_row_rays(K, np.array([800.0, 1590.0]))
    behind = pot.potential(paper_rt(0.0, 0.0, -12.0), K, rays, np.array([10.0, 10.0]), image_hw=np.array([900, 1600]))
    assert np.isnan(behind).all()
    out = pot.potential(paper_rt(0.0, 2.0, 0.0), K, rays, np.array([10.0, 10.0]), image_hw=np.array([900, 1600]))
    assert np.isfinite(out[0]) and np.isnan(out[1])          # moved 200 px right: 1590 leaves the 1600 px image


# ----------------------------------------------------------------------------- the straight-motion model
def test_straight_motion_through_the_rig() -> None:
    """CAM_FRONT gets the paper's step; every camera the same ego displacement, pure translations, k-fold."""
    s2e, _ = rig_arrays()
    m = pot.straight_motion(s2e, frames=3)
    np.testing.assert_allclose(m[0, :, :3, 3], np.outer([1, 2, 3], pot.PAPER_STEP), atol=1e-9)
    np.testing.assert_allclose(m[..., :3, :3], np.broadcast_to(np.eye(3), m.shape[:2] + (3, 3)), atol=1e-12)
    ego = np.einsum("nij,nj->ni", s2e[:, :3, :3], m[:, 0, :3, 3])
    np.testing.assert_allclose(ego, np.broadcast_to(ego[0], ego.shape), atol=1e-9)
    back = pot.camera_step(s2e)[CAMERAS.index("CAM_BACK")]
    assert back[2] < -3.0                                      # points get nearer to the past back camera


def test_front_potential_peaks_near_depth_over_tz() -> None:
    """Straight motion: at depth d the best k is about d / t_z (denominator vs numerator), and grows with depth."""
    s2e, ks = rig_arrays()
    m = pot.straight_motion(s2e, frames=16)[0]
    depths = np.array([10.0, 30.0, 50.0])
    p = pot.grid_potential(m, ks[0], (900, 1600), np.array([ks[0][0, 2] + 400]), depths)[..., 0]   # T x 3
    best = pot.optimal_frames(p)
    assert list(best) == [3, 9, 16]
    assert np.all(np.diff(p[:15, 2]) > 0)                     # 50 m: still rising at k = 15
    assert np.all(np.diff(p[3:, 0]) < 0)                      # 10 m: falling after k = 3
    inc = pot.relative_increase(p)
    np.testing.assert_allclose(inc, np.nanmax(p, 0) / p[0])
    assert inc[2] > 4 > inc[0]                                # the x4 resolution argument met far, not near


def test_optimal_frames_and_best_of_handle_no_projection() -> None:
    p = np.array([[1.0, np.nan, np.nan], [3.0, 2.0, np.nan], [2.0, 5.0, np.nan]])   # T = 3 x 3 points
    assert list(pot.optimal_frames(p)) == [2, 3, 0]
    np.testing.assert_array_equal(pot.best_of(p, 2), [3.0, 2.0, np.nan])
    np.testing.assert_array_equal(pot.relative_increase(p), [3.0, np.nan, np.nan])


# ----------------------------------------------------------------------------- real ego motion
def test_history_rows_stay_in_scene() -> None:
    prev = np.array([-1, 0, 1, 2, -1, 4])
    np.testing.assert_array_equal(pot.history_rows(prev, 3),
                                  [[-1, -1, -1], [0, -1, -1], [1, 0, -1], [2, 1, 0], [-1, -1, -1], [4, -1, -1]])


def moving_rig(frames: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A scene of ``frames`` rows on the embedded rig at 400 x 225, driving and turning with per-camera poses."""
    s2e, ks = rig_arrays()
    ks = ks.copy()
    ks[:, :2] /= 4
    yaw = np.cumsum(rng.normal(0, 0.05, frames))
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * 4.0, 0)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    e2g = make_transform(np.c_[xy, np.zeros(frames)], quat)
    cam_e2g = np.repeat(e2g[:, None], 6, 1).copy()
    cam_e2g[..., :3, 3] += rng.normal(0, 0.05, (frames, 6, 3))          # each camera its own pose
    return {"prev": np.r_[-1, np.arange(frames - 1)], "s2e": np.broadcast_to(s2e, (frames, 6, 4, 4)),
            "k": np.broadcast_to(ks, (frames, 6, 3, 3)), "hw": np.full((frames, 6, 2), [225, 400]), "e2g": e2g,
            "cam_e2g": cam_e2g}


def loop_displacement(point: np.ndarray, row: int, cam: int, w: dict, frames: int, same: bool) -> np.ndarray:
    """Oracle of :func:`centre_disparities` for one centre: plain loops over k and past cameras."""
    hist = pot.history_rows(w["prev"], frames)
    c2g = w["cam_e2g"][row, cam] @ w["s2e"][row, cam]
    out = np.zeros(frames)
    for k in range(frames):
        r = hist[row, k]
        for m in range(6) if r >= 0 else ():
            if same and m != cam:
                continue
            g2c = invert_transform(w["cam_e2g"][r, m] @ w["s2e"][r, m])
            uvs, ok = [], True
            for dd in (-0.25, 0.0, 0.25):
                p = point * (point[2] + dd) / point[2]
                q = g2c[:3, :3] @ (c2g[:3, :3] @ p + c2g[:3, 3]) + g2c[:3, 3]
                uv, z = project_points(w["k"][r, m], q)
                ok &= bool(z > pot.MIN_DEPTH)
                uvs.append(uv)
            ok &= bool(-0.5 <= uvs[1][0] < 399.5 and -0.5 <= uvs[1][1] < 224.5)
            if ok:
                out[k] = max(out[k], float(np.linalg.norm(uvs[2] - uvs[0])))
    return out


@pytest.mark.parametrize("same", [False, True])
def test_centre_disparities_equal_loop(same: bool) -> None:
    rng = np.random.default_rng(1)
    w = moving_rig(8, rng)
    n = 60
    row, cam = rng.integers(1, 8, n), rng.integers(0, 6, n)
    uv = np.stack([rng.uniform(0, 400, n), rng.uniform(60, 160, n)], -1)
    point = pot.pixel_rays(w["k"][row, cam], uv) * rng.uniform(3, 60, n)[:, None]
    disp = pot.centre_disparities(point, row, cam, pot.history_rows(w["prev"], 5), w["cam_e2g"] @ w["s2e"], w["k"],
                                  w["hw"])
    got = pot.best_camera(disp, cam, same_camera=same)
    want = np.stack([loop_displacement(point[i], row[i], cam[i], w, 5, same) for i in range(n)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert (got > 0).mean() > 0.3 and (got[row < 5, 4] == 0).all()      # no frame 5 back before row 5


def test_same_camera_never_beats_any_camera() -> None:
    rng = np.random.default_rng(2)
    w = moving_rig(6, rng)
    row, cam = np.full(40, 5), np.tile(np.arange(6), 7)[:40]
    point = pot.pixel_rays(w["k"][row, cam], np.stack([rng.uniform(0, 400, 40), np.full(40, 112.0)], -1)) * 15.0
    args = (point, row, cam, pot.history_rows(w["prev"], 4), w["cam_e2g"] @ w["s2e"], w["k"], w["hw"])
    disp = pot.centre_disparities(*args)
    same, every = pot.best_camera(disp, cam, same_camera=True), pot.best_camera(disp, cam)
    assert (same <= every).all() and (every > same).any()


def test_visible_centres_and_bands() -> None:
    s2e, ks = rig_arrays()
    ks = ks.copy()
    ks[:, :2] /= 4
    hw = np.full((1, 6, 2), [225, 400])
    centres = np.array([[20.0, 0.0, 0.5], [-30.0, 0.0, 0.5], [0.0, 0.0, 30.0]])    # ahead, behind, overhead
    box, cam = pot.visible_centres(centres, np.zeros(3, int), s2e[None], ks[None], hw)
    assert [(b, CAMERAS[c]) for b, c in zip(box, cam)] == [(0, "CAM_FRONT"), (1, "CAM_BACK")]
    np.testing.assert_array_equal(pot.depth_band(np.array([5.0, 20.0, 45.0, 70.0])), [0, 1, 2, -1])


def test_percent_reaching_aggregates_over_k() -> None:
    disp = np.array([[0.5, 2.0, 0.1], [0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.2, 0.3, 1.0]])
    np.testing.assert_allclose(pot.percent_reaching(disp, 1.0), [25.0, 50.0, 75.0])
    assert np.isnan(pot.percent_reaching(np.zeros((0, 3)), 1.0)).all()
