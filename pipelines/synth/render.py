"""Vectorised ray casting of a :class:`~pipelines.synth.world.World`: camera images, depth maps and LiDAR.

A sensor is an origin and a grid of ray directions ``[H, W, 3]`` (global frame). The ground plane is hit
analytically; each thing is tested only on the rays of its window (the image rectangle its box projects
to, or the LiDAR rows/columns it subtends), all its parts at once, with the slab method in its own frame.
Camera rays have unit z in the camera frame, so the ray parameter is the camera depth; LiDAR rays are
unit vectors, so it is the range. Shading is deferred: after visibility is resolved, each pixel's hit
point, face normal and surface coordinates give its albedo (world-anchored ground raster, textures on
each object's own surfaces), lit by the scene's sun and ambient light.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipelines.core.geometry import box_corners, clip_to_near, rot_z
from pipelines.core.vocabulary import CAMERAS
from pipelines.data.rig import Camera
from pipelines.synth import ground, shapes
from pipelines.synth.world import World

NEAR = 0.05                      # m, closest hit along a ray
GROUND, SKY = -1, -2             # hit ids besides part indices
LIDAR_ELEVATION = (-30.67, 10.67)  # HDL-32E beam elevations (deg), 32 beams evenly spaced
LIDAR_RANGE = (1.0, 70.0)         # m
HAZE_DISTANCE = 600.0             # m, atmospheric extinction length

_NOISE = np.random.default_rng(20230401).random((256, 256), dtype=np.float32)   # tileable value-noise lattice


@dataclass
class Hits:
    """Nearest hit per ray: parameter ``t`` (inf for none), hit id (part index, GROUND or SKY)."""

    t: np.ndarray       # H x W float64
    part: np.ndarray    # H x W int64
    seen: np.ndarray    # N: rays each thing covers when nothing else is drawn (unoccluded extent)


# ----------------------------------------------------------------------------- rays
def camera_rays(cam: Camera, cam2global: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin ``[3]`` and global ray directions ``[H, W, 3]`` through pixel centres (camera z = 1)."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], -1)
    d_cam = pix @ np.linalg.inv(cam.intrinsic).T
    return cam2global[:3, 3].copy(), d_cam @ cam2global[:3, :3].T


def lidar_directions(azimuths: int, beams: int) -> np.ndarray:
    """Unit directions ``[beams, azimuths, 3]`` in the LIDAR_TOP frame; row 0 is the lowest beam.

    Column j points at azimuth ``2 pi j / azimuths`` from the sensor's x axis, counter-clockwise.
    """
    el = np.deg2rad(np.linspace(LIDAR_ELEVATION[0], LIDAR_ELEVATION[1], beams))[:, None]
    az = (2 * np.pi * np.arange(azimuths) / azimuths)[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)


# ----------------------------------------------------------------------------- windows
def camera_windows(corners: np.ndarray, global2cam: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel windows ``[N, 4]`` (row0, row1, col0, col1; empty when row0 >= row1) of boxes ``[N, 8, 3]``.

    Box edges crossing the near plane are clipped, so the projected hull bounds every visible pixel.
    """
    p = corners @ global2cam[:3, :3].T + global2cam[:3, 3]                     # N x 8 x 3
    pts, ok = clip_to_near(p, NEAR)                                              # N x 20 x 3, N x 20
    z = np.where(ok, pts[..., 2], 1.0)
    uv = (pts[..., :2] / z[..., None]) * cam.intrinsic[[0, 1], [0, 1]] + cam.intrinsic[[0, 1], [2, 2]]
    big = 1e9
    u0 = np.where(ok, uv[..., 0], big).min(1)
    u1 = np.where(ok, uv[..., 0], -big).max(1)
    v0 = np.where(ok, uv[..., 1], big).min(1)
    v1 = np.where(ok, uv[..., 1], -big).max(1)
    win = np.stack([np.floor(v0), np.ceil(v1) + 1, np.floor(u0), np.ceil(u1) + 1], 1)
    win = np.clip(win, 0, [cam.height, cam.height, cam.width, cam.width]).astype(np.int64)
    empty = ~ok.any(1) | (win[:, 0] >= win[:, 1]) | (win[:, 2] >= win[:, 3])
    win[empty] = 0
    return win


def lidar_windows(centres: np.ndarray, yaws: np.ndarray, size_wlh: np.ndarray, origin: np.ndarray,
                  *, azimuths: int, beams: int, sensor_yaw: float, max_range: float) -> tuple[np.ndarray, list]:
    """Per box ``[N]``: its beams (start, stop) ``[N, 2]`` and columns (index arrays) of the LiDAR grid.

    Elevation bounds use the nearest and farthest points of the footprint (a box's top edge can rise above
    its corners' elevations); azimuths wrap around; boxes out of range get no beams.
    """
    rel = centres[:, :2] - origin[:2]
    c, s = np.cos(-yaws), np.sin(-yaws)
    local = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], 1)
    gap = np.maximum(np.abs(local) - size_wlh[:, [1, 0]] / 2, 0.0)
    d_min = np.linalg.norm(gap, axis=1)
    corners = box_corners(centres, size_wlh, yaws)[..., :2] - origin[:2]     # N x 8 x 2
    d_max = np.linalg.norm(corners, axis=-1).max(1)
    z_lo = -size_wlh[:, 2] / 2 + centres[:, 2] - origin[2]
    z_hi = size_wlh[:, 2] / 2 + centres[:, 2] - origin[2]
    e_hi = np.arctan2(z_hi, np.where(z_hi > 0, np.maximum(d_min, 1e-3), d_max))
    e_lo = np.arctan2(z_lo, np.where(z_lo < 0, np.maximum(d_min, 1e-3), d_max))
    el = np.deg2rad(np.linspace(LIDAR_ELEVATION[0], LIDAR_ELEVATION[1], beams))
    margin = np.deg2rad(2.0)
    rows = np.stack([np.searchsorted(el, e_lo - margin), np.searchsorted(el, e_hi + margin)], 1)
    rows[d_min > max_range] = 0
    az_c = np.arctan2(rel[:, 1], rel[:, 0])
    az = np.arctan2(corners[..., 1], corners[..., 0])
    d_az = np.angle(np.exp(1j * (az - az_c[:, None])))
    step = 2 * np.pi / azimuths
    pad = int(np.ceil(np.deg2rad(1.5) / step)) + 1     # the sensor is tilted slightly
    lo = np.floor((az_c + d_az.min(1) - sensor_yaw) / step).astype(np.int64) - pad
    hi = np.ceil((az_c + d_az.max(1) - sensor_yaw) / step).astype(np.int64) + pad + 1
    cols = [np.arange(azimuths) if d_min[i] < 0.5 else np.arange(lo[i], hi[i]) % azimuths
            for i in range(len(centres))]
    return rows, cols


# ----------------------------------------------------------------------------- casting
def _slab(o: np.ndarray, inv: np.ndarray, lo: np.ndarray, hi: np.ndarray, planes: np.ndarray | None = None,
          d: np.ndarray | None = None) -> np.ndarray:
    """Rays (origin ``[3]``, inverse directions ``[P, 3]``, object frame) vs. axis-aligned boxes ``[K, 3]``, each
    cut by its half-spaces ``planes [K, 2, 4]`` when given (then with the directions ``d [P, 3]``).

    Returns the entry parameter ``[K, P]`` (inf where a ray misses) by the slab method, axis by axis, then plane
    by plane (a convex part: the latest entry and the earliest exit).
    """
    t_in = t_out = None
    for a in range(3):
        ta = (lo[:, a, None] - o[a]) * inv[None, :, a]
        tb = (hi[:, a, None] - o[a]) * inv[None, :, a]
        near, far = np.minimum(ta, tb), np.maximum(ta, tb)
        t_in = near if t_in is None else np.maximum(t_in, near)
        t_out = far if t_out is None else np.minimum(t_out, far)
    for j in range(0 if planes is None else planes.shape[1]):
        n, c = planes[:, j, :3], planes[:, j, 3]
        nd = n @ d.T                                                                    # K x P
        room = (c - n @ o)[:, None]                                                     # K x 1
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = room / nd
        t_in = np.where(nd < 0, np.maximum(t_in, tp), t_in)
        t_out = np.where(nd > 0, np.minimum(t_out, tp), np.where((nd == 0) & (room < 0), -np.inf, t_out))
    return np.where((t_in <= t_out) & (t_in > NEAR), t_in, np.float32(np.inf))


def _hit_thing(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               planes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest part hit ``[P]`` (t, inf for none) and part index of rays ``d [P, 3]`` against one thing's parts
    (boxes ``[K, 3]``, cut by ``planes [K, 2, 4]`` where given)."""
    with np.errstate(divide="ignore", over="ignore"):
        inv = (1.0 / np.where(np.abs(d) < 1e-9, np.float32(1e-9), d)).astype(np.float32)
    box = _slab(o, inv, lo.min(0, keepdims=True), hi.max(0, keepdims=True))[0]
    t = np.full(d.shape[0], np.inf, dtype=np.float32)
    k = np.zeros(d.shape[0], dtype=np.int64)
    idx = np.nonzero(np.isfinite(box))[0]
    if len(idx) and (len(lo) > 1 or planes is not None):
        t_parts = _slab(o, inv[idx], lo, hi, planes, None if planes is None else d[idx])
        k[idx] = np.argmin(t_parts, 0)
        t[idx] = t_parts[k[idx], np.arange(len(idx))]
    elif len(idx):
        t[idx] = box[idx]
    return t, k


def ground_hits(origin: np.ndarray, dirs: np.ndarray, far: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter of the z = 0 plane ``[H, W]`` and the initial hit ids (GROUND or SKY)."""
    with np.errstate(divide="ignore"):
        t = np.where(dirs[..., 2] < -1e-9, -origin[2] / dirs[..., 2], np.inf)
    t = np.where(t * np.linalg.norm(dirs, axis=-1) <= far, t, np.inf)
    return t, np.where(np.isfinite(t), GROUND, SKY)


def cast(world: World, origin: np.ndarray, dirs: np.ndarray, *, centres: np.ndarray, yaws: np.ndarray,
         rows: np.ndarray, cols: list, far: float = np.inf) -> Hits:
    """Nearest hits of rays ``[H, W, 3]`` from ``origin`` against the ground and things.

    ``rows[i]`` (start, stop) and ``cols[i]`` (a slice or index array) select thing i's window of rays.
    """
    sc = world.scenery
    t, part = ground_hits(origin, dirs, far)
    seen = np.zeros(len(centres), dtype=np.int64)
    for i in np.nonzero(rows[:, 1] > rows[:, 0])[0]:
        r = slice(int(rows[i, 0]), int(rows[i, 1]))
        c = cols[i]
        d = dirs[r, c]
        shape = d.shape[:2]
        rot = rot_z(-yaws[i])
        o_local = (rot @ (origin - centres[i])).astype(np.float32)
        d_local = (d.reshape(-1, 3) @ rot.T).astype(np.float32)
        p0 = sc.first_part[i]
        parts = slice(p0, p0 + sc.n_parts[i])
        t_i, k = _hit_thing(o_local, d_local, sc.lo32[parts], sc.hi32[parts],
                            sc.planes32[parts] if sc.chamfered[parts].any() else None)
        t_i, k = t_i.reshape(shape).astype(np.float64), k.reshape(shape)
        hit = np.isfinite(t_i)
        seen[i] = int(hit.sum())
        if seen[i] == 0:
            continue
        t_old = t[r, c]
        closer = hit & (t_i < t_old)
        t[r, c] = np.where(closer, t_i, t_old)
        part[r, c] = np.where(closer, p0 + k, part[r, c])
    return Hits(t, part, seen)


def owners(world: World, part: np.ndarray) -> np.ndarray:
    """Thing index of each hit id (-1 for ground and sky)."""
    sc = world.scenery
    owner_of_part = np.repeat(np.arange(len(sc.n_parts)), sc.n_parts)
    return np.where(part >= 0, owner_of_part[np.maximum(part, 0)], -1)


# ----------------------------------------------------------------------------- textures
def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int, interp: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Sample ``img`` (2D or HxWxC float32) at texel coordinates ``x``, ``y`` ``[P]`` -> ``[P]`` or ``[P, C]``."""
    n = x.shape[0]
    width = 1024
    rows = max(1, -(-n // width))
    pad = rows * width - n
    mx = np.concatenate([x.astype(np.float32), np.zeros(pad, np.float32)]).reshape(rows, width)
    my = np.concatenate([y.astype(np.float32), np.zeros(pad, np.float32)]).reshape(rows, width)
    out = cv2.remap(img, mx, my, interp, borderMode=border)
    return out.reshape((rows * width,) + img.shape[2:])[:n]


def noise(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit feature size, tiling every 256 units."""
    return _remap(_NOISE, u, v, cv2.BORDER_WRAP)


def _lod(scale: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Weight in [0, 1] keeping texture features of size ``scale`` only where pixels resolve them."""
    return np.clip(1.5 - footprint / np.maximum(scale, 1e-3), 0.0, 1.0)


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _surface(world: World, part: np.ndarray, p_local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face axis ``[P]`` (0 x, 1 y, 2 z; a chamfer counts as 0), outward normal ``[P, 3]`` and face coordinates
    ``[P, 2]`` (m) of hits, in their thing's frame."""
    sc = world.scenery
    lo, hi = sc.lo32[part], sc.hi32[part]
    gap = np.minimum(np.abs(p_local - lo), np.abs(p_local - hi))
    axis = np.argmin(gap, 1)
    idx = np.arange(len(part))
    sign = np.where(np.abs(p_local[idx, axis] - hi[idx, axis]) < np.abs(p_local[idx, axis] - lo[idx, axis]),
                    np.float32(1), np.float32(-1))
    normal = np.zeros_like(p_local)
    normal[idx, axis] = sign
    a = np.where(axis == 0, p_local[:, 1], p_local[:, 0])
    b = np.where(axis == 2, p_local[:, 1], p_local[:, 2])
    cand = np.nonzero(sc.chamfered[part])[0]                                            # hits on chamfered parts
    planes = sc.planes32[part[cand]]                                                    # C x 2 x 4
    cut = np.abs(np.einsum("pjk,pk->pj", planes[..., :3], p_local[cand]) - planes[..., 3])   # C x 2
    cut = np.where(planes[..., :3].any(-1), cut, np.inf)
    j = np.argmin(cut, 1)
    near = cut[np.arange(len(cand)), j] < gap[cand, axis[cand]]
    on, j = cand[near], j[near]                                                         # hits on a chamfer
    axis[on], normal[on] = 0, sc.planes32[part[on], j, :3]
    a[on], b[on] = p_local[on, 1], p_local[on, 2]
    return axis, normal, np.stack([a, b], 1)


def _albedo(world: World, part: np.ndarray, p_local: np.ndarray, axis: np.ndarray, uv: np.ndarray,
            footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo ``[P, 3]`` float32 of part hits: noisy base colour, then per surface kind its pattern; and the hits
    on glossy glass (indices ``[G]``)."""
    sc = world.scenery
    kind, scale, seed = sc.kind[part], sc.scale[part], sc.seed[part]
    lo, hi = sc.lo32[part], sc.hi32[part]
    z_frac = (p_local[:, 2] - lo[:, 2]) / np.maximum(hi[:, 2] - lo[:, 2], np.float32(1e-6))
    side = axis != 2
    grain = noise(uv[:, 0] / scale + seed[:, 0], uv[:, 1] / scale + seed[:, 1]) * 2.0 - 1.0
    fine = noise(uv[:, 0] / (0.3 * scale) + seed[:, 1], uv[:, 1] / (0.3 * scale) + seed[:, 0]) * 2.0 - 1.0
    tex = grain * _lod(scale, footprint) + 0.5 * fine * _lod(0.3 * scale, footprint)
    out = sc.colour[part] * (1.0 + sc.amp[part] * tex)[:, None]
    cabin, bus = np.isin(kind, (shapes.CABIN, shapes.GLOSSY_CABIN)), np.isin(kind, (shapes.BUS, shapes.GLOSSY_BUS))
    glass = np.nonzero((cabin & side & (np.minimum(z_frac, 1 - z_frac) > 0.12))
                       | (bus & side & (z_frac > 0.48) & (z_frac < 0.86)))[0]
    out[glass] = _GLASS * (1.0 + 0.35 * tex[glass])[:, None]
    glossy = np.isin(kind[glass], (shapes.GLOSSY_CABIN, shapes.GLOSSY_BUS))
    gloss = np.concatenate([glass[glossy], np.nonzero(kind == shapes.SCREEN)[0]])
    st = np.nonzero(kind == shapes.STRIPES)[0]
    white = st[_frac((uv[st, 0] + uv[st, 1]) / 0.5) < 0.5]
    out[white] = _WHITE * (1.0 + 0.05 * tex[white])[:, None]
    fol = np.nonzero(kind == shapes.FOLIAGE)[0]
    out[fol] *= (0.55 + 0.9 * noise(uv[fol, 0] / 0.25 + seed[fol, 0], uv[fol, 1] / 0.25))[:, None]
    br = np.nonzero(kind == shapes.BRICK)[0]
    u, v = uv[br, 0], uv[br, 1]
    mortar = (_frac(v / 0.075) < 0.14) | (_frac(u / 0.24 + 0.5 * (np.floor(v / 0.075) % 2)) < 0.06)
    w = _lod(np.float32(0.04), footprint[br])
    out[br] *= (1.0 - 0.35 * mortar * w - 0.1 * (1 - w))[:, None]
    fac = np.nonzero(kind == shapes.FACADE)[0]
    walls, roofs = fac[side[fac]], fac[~side[fac]]
    out[walls] = _facade(out[walls], uv[walls, 0], p_local[walls, 2] - lo[walls, 2], scale[walls], seed[walls],
                         footprint[walls])
    out[roofs] = out[roofs] * 0.55 + 0.12
    return out, gloss


_GLASS = np.array([0.09, 0.11, 0.14], dtype=np.float32)
_WHITE = np.array([0.93, 0.93, 0.9], dtype=np.float32)


def _facade(wall: np.ndarray, u: np.ndarray, z: np.ndarray, floor_h: np.ndarray, seed: np.ndarray,
            footprint: np.ndarray) -> np.ndarray:
    """Building walls ``[P, 3]`` with a grid of windows (tinted per window, larger shop windows at street level).

    ``u`` runs along the wall, ``z`` up from its foot (m); ``floor_h`` is the storey height.
    """
    spacing = floor_h * 0.85
    cu, fz = u / spacing + seed[:, 0], z / floor_h
    col, row = np.floor(cu), np.floor(fz)
    fu, fz = cu - col, fz - row
    tall = np.where(row == 0, (fz > 0.1) & (fz < 0.8), (fz > 0.3) & (fz < 0.82))
    win = (fu > 0.18) & (fu < 0.82) & tall
    tint = _remap(_NOISE, (col * 7.0 + seed[:, 1]) % 256, (row * 13.0) % 256, cv2.BORDER_WRAP, cv2.INTER_NEAREST)
    glass = (np.array([0.1, 0.13, 0.17], np.float32) + np.array([0.25, 0.25, 0.28], np.float32) * tint[:, None])
    lod = _lod(floor_h * 0.3, footprint)[:, None]
    return np.where(win[:, None], lod * glass + (1 - lod) * (0.5 * glass + 0.5 * wall), wall * (1 - 0.25 * (1 - lod)))


def ground_albedo(world: World, xy: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Trilinear (mip-mapped) lookup of the ground colour raster at global points ``[P, 2]`` -> ``[P, 3]``."""
    levels = world.ground_colour()
    level = np.clip(np.log2(np.maximum(footprint, 1e-6) / ground.RES), 0, len(levels) - 1)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo)[:, None]
    out = np.zeros((len(xy), 3), dtype=np.float32)
    for k in range(len(levels)):
        use = (lo == k) | (lo + 1 == k)
        if not use.any():
            continue
        f = ground.RES * 2 ** k
        colour = _remap(levels[k], xy[use, 0] / f - 0.5, xy[use, 1] / f - 0.5,
                        cv2.BORDER_REFLECT_101) * np.float32(1 / 255)
        weight = np.where(lo[use] == k, 1 - frac[use, 0], frac[use, 0])[:, None]
        out[use] += weight * colour
    grain = (noise(xy[:, 0] / 0.03, xy[:, 1] / 0.03) - 0.5) * 0.25 * _lod(np.full_like(footprint, 0.04), footprint)
    return out * (1.0 + grain)[:, None]


# ----------------------------------------------------------------------------- shading
def sky_colour(world: World, dirs: np.ndarray) -> np.ndarray:
    """Sky radiance ``[P, 3]`` for unit directions ``[P, 3]`` (fixed in the world: clouds at infinity)."""
    el = np.clip(dirs[:, 2], 0.0, 1.0)
    base = world.sky_horizon + (world.sky_zenith - world.sky_horizon) * np.sqrt(el)[:, None]
    h = np.maximum(dirs[:, 2], 0.02) + 0.08
    cloud = noise(dirs[:, 0] / h * 1.6 + world.index * 17.0, dirs[:, 1] / h * 1.6)
    cloud = np.clip((cloud - 0.45) * 2.5, 0, 1) * np.clip(el * 8, 0, 1)
    glow = np.clip(dirs @ world.sun, 0, 1) ** 32 * 0.5
    return (base * (1 - 0.8 * cloud[:, None]) + 0.9 * cloud[:, None] + glow[:, None]).astype(np.float32)


def shade(world: World, hits: Hits, origin: np.ndarray, dirs: np.ndarray, centres: np.ndarray, yaws: np.ndarray,
          focal: float) -> np.ndarray:
    """Radiance ``[H, W, 3]`` (float32, ~[0, 1]) of resolved hits, with haze towards the horizon."""
    shape = hits.t.shape
    d = dirs.reshape(-1, 3).astype(np.float32)
    t = hits.t.reshape(-1).astype(np.float32)
    part = hits.part.reshape(-1)
    norm = np.sqrt(np.einsum("ij,ij->i", d, d))
    out = np.empty((len(t), 3), dtype=np.float32)
    sky = np.nonzero(part == SKY)[0]
    out[sky] = sky_colour(world, d[sky] / norm[sky, None])
    gnd = np.nonzero(part == GROUND)[0]
    xy = origin[:2].astype(np.float32) + t[gnd, None] * d[gnd, :2]
    fp = t[gnd] * norm[gnd] / focal / np.maximum(np.abs(d[gnd, 2]) / norm[gnd], np.float32(0.05))
    light_g = np.float32(world.ambient + world.sun_strength * max(world.sun[2], 0.0))
    out[gnd] = ground_albedo(world, xy, fp) * light_g
    obj = np.nonzero(part >= 0)[0]
    if len(obj):
        p = origin + t[obj, None].astype(np.float64) * d[obj]
        out[obj] = _shade_parts(world, part[obj], p, d[obj] / norm[obj, None], t[obj] * norm[obj] / focal,
                                centres, yaws)
    dist = t * norm
    dist[sky] = 0.0
    keep = np.exp(-dist / np.float32(HAZE_DISTANCE))[:, None]
    out = out * keep + world.sky_horizon.astype(np.float32) * (1 - keep)
    return out.reshape(shape + (3,))


def _shade_parts(world: World, part: np.ndarray, p: np.ndarray, unit_d: np.ndarray, spread: np.ndarray,
                 centres: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Lambertian radiance ``[P, 3]`` of hits on parts (global points ``[P, 3]``); lamps emit, and glossy glass
    adds the sky it mirrors."""
    owner = owners(world, part)
    c, s = np.cos(yaws[owner]).astype(np.float32), np.sin(yaws[owner]).astype(np.float32)
    rel = (p - centres[owner]).astype(np.float32)
    p_local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    axis, n_local, uv = _surface(world, part, p_local)
    normal = np.stack([c * n_local[:, 0] - s * n_local[:, 1], s * n_local[:, 0] + c * n_local[:, 1], n_local[:, 2]], 1)
    cos_view = np.abs(np.sum(normal * unit_d, 1))
    footprint = spread / np.maximum(cos_view, 0.1)
    albedo, gloss = _albedo(world, part, p_local, axis, uv, footprint)
    light = world.ambient * (0.8 + 0.2 * normal[:, 2]) + world.sun_strength * np.maximum(normal @ world.sun32, 0)
    out = albedo * light[:, None]
    lamp = np.nonzero(world.scenery.kind[part] == shapes.LAMP)[0]
    out[lamp] = albedo[lamp] * np.float32(LAMP_RADIANCE)
    if len(gloss):
        out[gloss] += _reflection(world, unit_d[gloss], normal[gloss], cos_view[gloss])
    return out


LAMP_RADIANCE = 1.1     # a lamp's radiance per unit of its colour, whatever the sun (a sunlit white wall: ~1)


def _reflection(world: World, unit_d: np.ndarray, normal: np.ndarray, cos_view: np.ndarray) -> np.ndarray:
    """What glass ``[P]`` mirrors ``[P, 3]``: the sky above its horizon, the dim street below, more at grazing
    angles (a Schlick-like weight)."""
    r = unit_d - 2 * np.sum(unit_d * normal, 1, keepdims=True) * normal
    sky = sky_colour(world, r / np.linalg.norm(r, axis=1, keepdims=True))
    seen = np.where((r[:, 2] > 0)[:, None], sky, np.float32(world.ambient * 0.5))
    weight = 0.2 + 0.6 * (1 - cos_view) ** 2
    return (seen * weight[:, None]).astype(np.float32)


# ----------------------------------------------------------------------------- sensors
def camera_pose(world: World, cam: Camera, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Ego -> global and camera -> global ``[4, 4]`` at time ``t``."""
    ego = world.ego2global(t)
    return ego, ego @ cam.sensor2ego


def render_camera(world: World, cam: Camera, t: float, with_image: bool = True) -> dict:
    """Render one camera at time ``t``.

    Returns ``depth`` (H x W float32 camera depth, inf for sky), ``image`` (H x W x 3 uint8 RGB, with
    sensor noise) unless ``with_image`` is False, and per thing ``seen`` (unoccluded pixels) and ``visible``.
    """
    _, cam2global = camera_pose(world, cam, t)
    origin, dirs = camera_rays(cam, cam2global)
    centres, yaws = world.poses(t)
    corners = box_corners(centres, world.scenery.size, yaws)
    win = camera_windows(corners, np.linalg.inv(cam2global), cam)
    cols = [slice(int(a), int(b)) for a, b in win[:, 2:]]
    hits = cast(world, origin, dirs, centres=centres, yaws=yaws, rows=win[:, :2], cols=cols)
    owner = owners(world, hits.part)
    visible = np.bincount(owner[owner >= 0], minlength=len(centres))
    out = {"depth": hits.t.astype(np.float32), "seen": hits.seen, "visible": visible}
    if with_image:
        out["image"] = _expose(world, cam, t, shade(world, hits, origin, dirs, centres, yaws, cam.intrinsic[0, 0]))
    return out


def _expose(world: World, cam: Camera, t: float, radiance: np.ndarray) -> np.ndarray:
    """Camera response: exposure gain, a little optical blur, Gaussian sensor noise, 8-bit quantisation."""
    ci = CAMERAS.index(cam.name)
    img = radiance * np.float32(world.exposure[ci] * 255.0)
    img = cv2.GaussianBlur(img, (3, 3), 0.55)
    rng = np.random.default_rng([world.cfg.seed, world.index, ci, int(round(t * 1e6)) + 10 ** 9])
    img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(world.cfg.noise_std)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_lidar(world: World, lidar2ego: np.ndarray, t: float, azimuths: int, beams: int,
                 max_range: float = LIDAR_RANGE[1]) -> np.ndarray:
    """One LIDAR_TOP sweep at time ``t`` -> points ``[N, 5]`` float32 (x, y, z, intensity, ring), sensor frame."""
    lidar2global = world.ego2global(t) @ lidar2ego
    d_sensor = lidar_directions(azimuths, beams)
    dirs = d_sensor @ lidar2global[:3, :3].T
    origin = lidar2global[:3, 3].copy()
    centres, yaws = world.poses(t)
    sensor_yaw = float(np.arctan2(lidar2global[1, 0], lidar2global[0, 0]))
    rows, cols = lidar_windows(centres, yaws, world.scenery.size, origin, azimuths=azimuths, beams=beams,
                               sensor_yaw=sensor_yaw, max_range=max_range)
    hits = cast(world, origin, dirs, centres=centres, yaws=yaws, rows=rows, cols=cols, far=max_range)
    rng = np.random.default_rng([world.cfg.seed, world.index, 99, int(round(t * 1e6)) + 10 ** 9])
    keep = np.isfinite(hits.t) & (hits.t >= LIDAR_RANGE[0]) & (hits.t <= max_range)
    r = hits.t[keep] + rng.normal(0.0, 0.01, int(keep.sum()))
    xyz = d_sensor[keep] * r[:, None]
    intensity = _intensity(world, hits, keep, origin, dirs)
    ring = np.broadcast_to(np.arange(beams)[:, None], keep.shape)[keep]
    return np.concatenate([xyz, intensity[:, None], ring[:, None]], 1).astype(np.float32)


def _intensity(world: World, hits: Hits, keep: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """LiDAR return intensity (0..255): reflectivity times incidence cosine (markings and cones shine)."""
    part = hits.part[keep]
    d = dirs[keep]
    p = origin + hits.t[keep, None] * d
    refl = np.empty(len(part), dtype=np.float64)
    cosine = np.full(len(part), 0.7)
    gnd = part == GROUND
    colour = _remap(world.ground_colour()[0], p[gnd, 0] / ground.RES - 0.5, p[gnd, 1] / ground.RES - 0.5,
                    cv2.BORDER_REFLECT_101) * np.float32(1 / 255)
    refl[gnd] = np.clip(colour.mean(1) * 1.3 - 0.1, 0.02, 1.0) ** 2
    cosine[gnd] = np.abs(d[gnd, 2])
    refl[~gnd] = world.scenery.reflect[part[~gnd]]
    return np.clip(255.0 * refl * (0.3 + 0.7 * cosine), 0, 255).round()


