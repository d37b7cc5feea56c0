"""The ground: a world-anchored raster (0.1 m texels) of surface classes and of colour.

Texel ``(row, col)`` covers global ``x in [col, col+1) * RES``, ``y in [row, row+1) * RES`` (row 0 at y = 0;
the nuScenes map PNG is this raster flipped upside down). Colour is painted once per scene: asphalt with
noise, stains and lane markings, kerbs, paved sidewalks, grass verges and the baked shadows of static
objects, so consecutive frames see exactly the same texture.
"""
from __future__ import annotations

import cv2
import numpy as np

from pipelines.synth.road import CrossSection, Path

RES = 0.1                      # metres per texel
VERGE, SIDEWALK, KERB, ROAD = 0, 1, 2, 3
MIP_LEVELS = 4                 # colour pyramid: 0.1, 0.2, 0.4, 0.8 m texels
_SHIFT = 3                     # cv2 fixed-point bits for sub-texel drawing


def _pts(xy: np.ndarray) -> np.ndarray:
    """Global metres ``[P, 2]`` -> cv2 fixed-point texel coordinates (int32)."""
    return np.round(np.asarray(xy) / RES * (1 << _SHIFT) - 0.5 * (1 << _SHIFT)).astype(np.int32)


def _band(img: np.ndarray, path: Path, half: float, value, step: int = 4) -> None:
    """Draw a band of half width ``half`` metres along ``path``."""
    xy = path.xy[::step] if len(path.xy) > 2 * step else path.xy
    xy = np.concatenate([xy, path.xy[-1:]])
    cv2.polylines(img, [_pts(xy)], False, value, thickness=max(1, int(round(2 * half / RES))),
                  lineType=cv2.LINE_8, shift=_SHIFT)


def class_raster(shape: tuple[int, int], roads: list[Path], section: CrossSection) -> np.ndarray:
    """Surface classes ``[H, W]`` uint8: sidewalks, then kerbs, then roads of all streets (junctions open up)."""
    img = np.zeros(shape, dtype=np.uint8)
    for half, value in ((section.half_width, SIDEWALK), (section.half_road + 0.25, KERB), (section.half_road, ROAD)):
        for path in roads:
            _band(img, path, half, value)
    return img


def lookup(raster: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Nearest texel of ``raster`` at global points ``[..., 2]``; outside the raster -> 0 (verge)."""
    col = np.floor(xy[..., 0] / RES).astype(np.int64)
    row = np.floor(xy[..., 1] / RES).astype(np.int64)
    inside = (row >= 0) & (row < raster.shape[0]) & (col >= 0) & (col < raster.shape[1])
    out = np.zeros(xy.shape[:-1], dtype=raster.dtype)
    out[inside] = raster[row[inside], col[inside]]
    return out


def map_mask_png(classes: np.ndarray) -> bytes:
    """nuScenes semantic-prior map: 255 on drivable surface and sidewalks, row 0 at the top (max y)."""
    mask = np.where(classes > VERGE, 255, 0).astype(np.uint8)[::-1]
    ok, buf = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    assert ok
    return buf.tobytes()


# ----------------------------------------------------------------------------- colour
def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Band-limited noise ``[H, W]`` (mean 0, std ~1) with features of ``cell`` metres."""
    k = max(1, int(round(cell / RES)))
    small = rng.standard_normal((shape[0] // k + 3, shape[1] // k + 3)).astype(np.float32)
    big = cv2.resize(small, ((shape[1] // k + 3) * k, (shape[0] // k + 3) * k), interpolation=cv2.INTER_CUBIC)
    return big[:shape[0], :shape[1]]


def _dashes(path: Path, d: float, on: float, off: float, phase: float) -> list[np.ndarray]:
    """Dash polylines along the parallel of ``path`` at offset ``d``."""
    line = path.offset(d)
    starts = np.arange(phase, line.total - on, on + off)
    steps = np.linspace(0.0, on, 5)
    return [_pts(line.at(s + steps)[0]) for s in starts]


def _lines(img: np.ndarray, polylines: list[np.ndarray], colour, width_m: float, line: int = cv2.LINE_AA) -> None:
    """Draw fixed-point polylines ``width_m`` metres wide."""
    if polylines:
        cv2.polylines(img, polylines, False, colour, thickness=max(1, int(round(width_m / RES))), lineType=line,
                      shift=_SHIFT)


def _markings(img: np.ndarray, main: Path, section: CrossSection, rng: np.random.Generator) -> None:
    """Centre line, lane dividers, the parking-strip edge and crossings on the main road."""
    white, yellow = (0.86, 0.86, 0.84), (0.85, 0.68, 0.18)
    if rng.random() < 0.5:
        _lines(img, [_pts(main.offset(o).xy) for o in (-0.12, 0.12)], yellow, 0.12)
    else:
        _lines(img, _dashes(main, 0.0, 3.0, 6.0, rng.uniform(0, 9)), white, 0.14)
    for side in (-1, 1):
        for lane in range(1, section.lanes):
            _lines(img, _dashes(main, side * lane * section.lane_width, 3.0, 9.0, rng.uniform(0, 12)), white, 0.13)
        _lines(img, [_pts(main.offset(side * section.carriageway).xy)], white, 0.12)


def _crossing(img: np.ndarray, main: Path, section: CrossSection, s: float) -> None:
    """A zebra crossing across the main road at centreline distance ``s`` (3 m deep)."""
    stripes = np.arange(-section.half_road + 0.3, section.half_road - 0.3, 1.0)
    for d in stripes:
        corners = [main.at(s + ds)[0] + (d + dd) * _normal(main, s + ds)
                   for ds, dd in ((-1.5, 0), (1.5, 0), (1.5, 0.5), (-1.5, 0.5))]
        cv2.fillConvexPoly(img, _pts(np.array(corners)), (0.88, 0.88, 0.86), lineType=cv2.LINE_AA, shift=_SHIFT)


def _normal(path: Path, s: float) -> np.ndarray:
    h = path.at(s)[1]
    return np.array([-np.sin(h), np.cos(h)])


def _sidewalk_joints(img: np.ndarray, classes: np.ndarray, roads: list[Path], section: CrossSection,
                     tile: float) -> None:
    """Paving joints on sidewalks only: lines along them and short cross lines every ``tile`` metres."""
    mask = np.zeros(classes.shape, dtype=np.uint8)
    for path in roads:
        for side in (-1, 1):
            along = [section.half_road + k * tile for k in range(1, int(section.sidewalk / tile) + 1)]
            _lines(mask, [_pts(path.offset(side * d).xy) for d in along], 1, 0.03, cv2.LINE_8)
            a = path.offset(side * (section.half_road + 0.3))
            b = path.offset(side * section.half_width)
            s = np.arange(0.0, path.total, tile)
            pa, pb = a.at(np.interp(s, path.length, a.length))[0], b.at(np.interp(s, path.length, b.length))[0]
            _lines(mask, [_pts(np.stack([p, q])) for p, q in zip(pa, pb)], 1, 0.03, cv2.LINE_8)
    img[(mask > 0) & (classes == SIDEWALK)] *= np.float32(0.65)


def paint(classes: np.ndarray, roads: list[Path], section: CrossSection, crossings: list[float],
          shadows: list[np.ndarray], shadow_factor: float, rng: np.random.Generator) -> list[np.ndarray]:
    """Colour raster pyramid: ``MIP_LEVELS`` uint8 ``[H / 2^i, W / 2^i, 3]`` RGB albedos (255 = 1).

    Shadows of static objects are baked in: inside them the ground keeps ``shadow_factor`` of its brightness.
    """
    shape = classes.shape
    asphalt = np.array([0.25, 0.25, 0.26]) * rng.uniform(0.8, 1.2)
    palette = np.stack([
        np.array([0.3, 0.38, 0.18]) * rng.uniform(0.8, 1.2) if rng.random() < 0.6 else np.array([0.45, 0.4, 0.32]),
        np.array([0.55, 0.53, 0.5]) * rng.uniform(0.85, 1.15), np.array([0.62, 0.62, 0.6]), asphalt,
    ]).astype(np.float32)
    lut = np.zeros((1, 256, 3), dtype=np.float32)
    lut[0, :4] = palette
    img = cv2.LUT(cv2.merge([classes] * 3), lut)                     # H x W x 3 albedo (cv2: no temporaries)
    factor = cv2.addWeighted(_smooth_noise(rng, shape, 3.0), 0.1, _smooth_noise(rng, shape, 0.6), 0.1, 1.0)
    grain_amp = np.full((1, 256), 0.09, dtype=np.float32)
    grain_amp[0, VERGE] = 0.16
    cv2.accumulateProduct(rng.standard_normal(shape, dtype=np.float32), cv2.LUT(classes, grain_amp), factor)
    img = cv2.multiply(img, cv2.merge([factor] * 3))
    for _ in range(int(shape[0] * shape[1] * RES * RES / 60)):   # oil stains and patches on the road
        c = (int(rng.integers(shape[1])), int(rng.integers(shape[0])))
        axes = (int(rng.integers(3, 25)), int(rng.integers(3, 12)))
        if classes[c[1], c[0]] == ROAD:
            angle = float(rng.uniform(0, 180))   # drawn before the colour: the world's random stream keeps its order
            cv2.ellipse(img, c, axes, angle, 0, 360, (asphalt * rng.uniform(0.6, 1.3)).tolist(), -1)
    _sidewalk_joints(img, classes, roads, section, float(rng.uniform(0.8, 1.6)))
    main = roads[0]
    _markings(img, main, section, rng)
    for s in crossings:
        _crossing(img, main, section, s)
    if shadows:
        mask = np.zeros(shape, dtype=np.uint8)
        for poly in shadows:
            cv2.fillConvexPoly(mask, _pts(poly), 1, lineType=cv2.LINE_8, shift=_SHIFT)
        img[mask > 0] *= np.float32(shadow_factor)
    levels = [cv2.convertScaleAbs(img, alpha=255.0)]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels
