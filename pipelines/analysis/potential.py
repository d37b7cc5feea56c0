"""The paper's localization-potential analysis (section 3) of a rig and, optionally, of a dataset's real ego motion:
the tables and the figures ``sfcli potential`` writes (:mod:`pipelines.stages.potential` reads the inputs and writes
the outputs).

- (a) :func:`optimal_figure`: per camera, the best time difference k in 1..T over principal-row image column x
  depth 10-60 m, same-image projections only, under the paper's mean straight motion
  (:data:`pipelines.analysis.localization.PAPER_STEP`, CAM_FRONT frame, moved into each camera through the rig);
- (b) :func:`increase_figure`: best-of-T potential over k = 1 (log colour scale) with the x4 contour of the
  resolution argument (1/4 -> 1/16 features);
- (c) :func:`percent_figure`: percent of GT centres whose projection moves >= 1 feature pixel (thick) and >= 1
  image pixel (thin) for a 0.5 m depth change, against the number K of aggregated past keyframes, by camera and
  depth band (real camera poses, :func:`ingest_tables`);
- the tables: :func:`straight_tables`, :func:`motion_table`, the straight-motion :func:`probes` and the centre
  table of (c).

The rig is a :class:`pipelines.data.rig.Rig` (its cameras as arrays: ``names``, ``sensor2ego``, ``intrinsic``,
``hw``) with a CAM_FRONT camera.
"""
from __future__ import annotations

import cv2
import numpy as np

from pipelines.analysis import localization as pot
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import apply_transform, invert_transform
from pipelines.core.vocabulary import CAMERA_LAYOUT
from pipelines.data.rig import Rig
from pipelines.evaluation.plots import Axes, draw_frame, fixed, legend_row, text

PROBE_DEPTHS = (10.0, 30.0, 50.0)
PROBE_FRAMES = (1, 2, 4, 8, 16)
PANEL_ORDER = sum(CAMERA_LAYOUT, ())   # fronts then backs, each left to right as they sit on the car
DEPTH_RANGE = (10.0, 60.0)
DEPTH_STEP = 0.25          # m between grid depths
COLUMN_STEP = 4            # px between grid columns
CHUNK = 4096               # GT centres per vectorised step
BAND_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (60, 60, 60))   # BGR: 0-20, 20-40, 40-60, all
WHITE = (255, 255, 255)


# ----------------------------------------------------------------------------- (a), (b): straight motion
def grid_axes(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Image columns ``[U]`` and depths ``[D]`` of the straight-motion grids."""
    columns = np.arange(0, rig.hw[1], COLUMN_STEP, dtype=np.float64)
    depths = np.arange(DEPTH_RANGE[0], DEPTH_RANGE[1] + DEPTH_STEP / 2, DEPTH_STEP)
    return columns, depths


def straight_grids(rig: Rig, frames: int, run: StageRun) -> dict[str, np.ndarray]:
    """Per camera, over depth x column: best k, best-of-T and k = 1 potentials, their ratio (each ``[N, D, U]``)."""
    columns, depths = grid_axes(rig)
    motion = pot.straight_motion(rig.sensor2ego, reference=rig.names.index("CAM_FRONT"), frames=frames)
    out = {"optimal": [], "best": [], "first": [], "increase": []}
    for n in run.track(range(len(rig.names)), len(rig.names), "straight motion, per camera"):
        p = pot.grid_potential(motion[n], rig.intrinsic[n], rig.hw, columns, depths)          # T x D x U
        out["optimal"].append(pot.optimal_frames(p))
        out["best"].append(pot.best_of(p, frames))
        out["first"].append(p[0])
        out["increase"].append(pot.relative_increase(p))
        run.items += p.size
    return {k: np.stack(v) for k, v in out.items()} | {"columns": columns, "depths": depths}


def probes(rig: Rig) -> list[dict]:
    """CAM_FRONT potentials of the straight-motion model at the probe columns x depths x frames: the best of
    k = 1..frames (px/m at the rig's image size; null where the column is outside the image or no k projects
    into the past image)."""
    n = rig.names.index("CAM_FRONT")
    k = rig.intrinsic[n]
    columns = (float(k[0, 2]), float(k[0, 2]) + 400.0, 1590.0)
    motion = pot.straight_motion(rig.sensor2ego, reference=n, frames=max(PROBE_FRAMES))[n]
    p = pot.grid_potential(motion, k, rig.hw, np.array(columns), np.array(PROBE_DEPTHS))     # T x D x U
    rows = []
    for j, col in enumerate(columns):
        for i, depth in enumerate(PROBE_DEPTHS):
            for f in PROBE_FRAMES:
                v = pot.best_of(p[:, i, j], f) if col < rig.hw[1] - 0.5 else np.nan   # the column is in the image
                rows.append({"camera": "CAM_FRONT", "column": round(col, 3), "depth": depth, "frames": f,
                             "px_per_m": None if np.isnan(v) else round(float(v), 4)})
    return rows


def motion_table(rig: Rig) -> dict:
    """The straight-motion model: the CAM_FRONT step and its translation in each camera's frame (m per keyframe)."""
    steps = pot.camera_step(rig.sensor2ego, reference=rig.names.index("CAM_FRONT"))            # N x 3
    return {"model": "straight, no rotation", "step_cam_front_m": list(pot.PAPER_STEP),
            "camera_step_m": {n: [round(float(v), 4) for v in s] for n, s in zip(rig.names, steps)}}


def straight_tables(rig: Rig, grids: dict[str, np.ndarray]) -> dict:
    """Per camera: valid share, median best k and median gain over k = 1 by depth, share of the grid gaining x4."""
    depths, out = grids["depths"], {}
    for n, name in enumerate(rig.names):
        opt, inc = grids["optimal"][n], grids["increase"][n]
        by_depth = {}
        for d in (10, 20, 30, 40, 50, 60):
            i = int(np.argmin(np.abs(depths - d)))
            ks, r = opt[i][opt[i] > 0], inc[i][np.isfinite(inc[i])]
            by_depth[str(d)] = {"median_optimal_k": float(np.median(ks)) if len(ks) else None,
                                "median_increase": round(float(np.median(r)), 3) if len(r) else None}
        finite = inc[np.isfinite(inc)]
        out[name] = {"valid_percent": round(100.0 * float((opt > 0).mean()), 2),
                     "percent_increase_at_least_x4": round(100.0 * float((finite >= 4).mean()), 2)
                     if len(finite) else None,
                     "by_depth": by_depth}
    return out


def straight_motion_tables(rig: Rig, grids: dict[str, np.ndarray], frames: int, stride: int) -> dict:
    """The straight-motion part of ``potential.json``: image size, T, stride, the motion model, the grid, the
    per-camera tables and the probes."""
    return {"image_size": [rig.hw[1], rig.hw[0]], "frames": frames, "stride": stride, "motion": motion_table(rig),
            "grid": {"columns_px": [0, rig.hw[1], COLUMN_STEP], "row": "principal row (c_y)",
                     "depths_m": [*DEPTH_RANGE, DEPTH_STEP]},
            "straight": straight_tables(rig, grids), "probes": probes(rig)}


# ----------------------------------------------------------------------------- (c): real ego motion
def centre_pairs(data: dict[str, np.ndarray], frames: int) -> dict[str, np.ndarray]:
    """Visible (centre, camera) pairs of rows with at least one past keyframe: row, camera, camera-frame point."""
    history = pot.history_rows(data["prev"], frames)
    box, cam = pot.visible_centres(data["centre"], data["box_row"], data["cam2bev"], data["cam_intrinsic"],
                                   data["image_hw"])
    row = data["box_row"][box]
    keep = history[row, 0] >= 0
    box, cam, row = box[keep], cam[keep], row[keep]
    point = apply_transform(invert_transform(data["cam2bev"][row, cam]), data["centre"][box])   # P x 3
    return {"row": row, "cam": cam, "point": point, "history": history}


def ingest_disparities(data: dict[str, np.ndarray], pairs: dict[str, np.ndarray], run: StageRun) -> dict:
    """Displacements ``[P, T]`` of a 0.5 m depth change, into any past camera and into the same camera only."""
    cam2global = data["cam_ego2global"] @ data["cam_sensor2ego"]                          # N x C x 4 x 4
    n = len(pairs["row"])
    out = {"all": [], "same": []}
    for a in run.track(range(0, n, CHUNK), -(-n // CHUNK), "GT centres, real ego motion"):
        s = slice(a, a + CHUNK)
        args = (pairs["point"][s], pairs["row"][s], pairs["cam"][s], pairs["history"], cam2global,
                data["cam_intrinsic"], data["image_hw"])
        disp = pot.centre_disparities(*args)                                               # P x T x C
        out["all"].append(pot.best_camera(disp, pairs["cam"][s]))
        out["same"].append(pot.best_camera(disp, pairs["cam"][s], same_camera=True))
        run.items += len(pairs["row"][s])
    frames = pairs["history"].shape[1]
    return {k: np.concatenate(v) if v else np.zeros((0, frames)) for k, v in out.items()}


def band_names() -> list[str]:
    """Labels of the depth bands and of all depths."""
    return [f"{lo:g}-{hi:g} m" for lo, hi in pot.CENTRE_DEPTH_BANDS] + ["all"]


def percent_table(disp: np.ndarray, pairs: dict[str, np.ndarray], names: list[str], pixels: float) -> dict:
    """camera (and "all cameras") -> band -> percent ``[T]`` of centres reaching ``pixels`` for K = 1..T."""
    band = pot.depth_band(pairs["point"][:, 2])
    out = {}
    for c, name in [*enumerate(names), (-1, "all cameras")]:
        in_cam = pairs["cam"] == c if c >= 0 else np.ones(len(band), bool)
        masks = [in_cam & (band == b) for b in range(len(pot.CENTRE_DEPTH_BANDS))] + [in_cam]
        out[name] = {label: [None if np.isnan(v) else round(float(v), 2) for v in pot.percent_reaching(disp[m], pixels)]
                     for label, m in zip(band_names(), masks)}
    return out


def count_table(pairs: dict[str, np.ndarray], names: list[str]) -> dict:
    """camera -> band -> number of (centre, camera) pairs."""
    band = pot.depth_band(pairs["point"][:, 2])
    return {name: {**{label: int(((pairs["cam"] == c) & (band == b)).sum())
                      for b, label in enumerate(band_names()[:-1])}, "all": int((pairs["cam"] == c).sum())}
            for c, name in enumerate(names)}


def ingest_tables(data: dict[str, np.ndarray], frames: int, stride: int, run: StageRun, *, url: str) -> dict:
    """The centre table (c) of the columns :func:`pipelines.stages.potential.read_ingest` read from ingest store
    ``url``."""
    pairs = centre_pairs(data, frames)
    if not len(pairs["row"]):
        raise StageError(f"--ingest {url}: no GT box centre is visible in a camera of a sample with a past "
                         f"keyframe; the centre table needs scenes of at least two keyframes with boxes")
    disp = ingest_disparities(data, pairs, run)
    names = [str(c) for c in data["cameras"]]
    return {"ingest": url, "stride": stride, "frames": frames, "depth_change_m": pot.DEPTH_CHANGE,
            "samples": int(len(data["prev"])), "centres": int(len(pairs["row"])),
            "image_hw": sorted({(int(h), int(w)) for h, w in data["image_hw"].reshape(-1, 2)}),
            "counts": count_table(pairs, names),
            "percent_stride": percent_table(disp["all"], pairs, names, float(stride)),
            "percent_full": percent_table(disp["all"], pairs, names, 1.0),
            "percent_stride_same_camera": percent_table(disp["same"], pairs, names, float(stride)),
            "median_px_full": {name: [round(float(np.median(np.maximum.accumulate(disp["all"][pairs["cam"] == c],
                                                                                 axis=1)[:, k])), 3)
                                      if (pairs["cam"] == c).any() else None for k in range(frames)]
                               for c, name in enumerate(names)}}


# ----------------------------------------------------------------------------- figures
def colour_lut(levels: int) -> np.ndarray:
    """``[levels, 3]`` BGR viridis colours."""
    return cv2.applyColorMap(np.linspace(0, 255, levels).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]


def panel_layout(names: tuple[str, ...]) -> list[tuple[str, int, int]]:
    """(camera, grid row, grid column) of each camera: fronts on top (left to right), backs below."""
    order = [c for c in PANEL_ORDER if c in names] + [c for c in names if c not in PANEL_ORDER]
    return [(c, i // 3, i % 3) for i, c in enumerate(order)]


def heat_panel(img: np.ndarray, ax: Axes, colours: np.ndarray, title: str, width: float) -> None:
    """Draw ``colours [D, U, 3]`` (row 0 = nearest depth) into ``ax`` with labelled axes (column x depth)."""
    tile = cv2.resize(np.ascontiguousarray(colours[::-1]), (ax.width, ax.height), interpolation=cv2.INTER_NEAREST)
    img[ax.top:ax.top + ax.height, ax.left:ax.left + ax.width] = tile
    xt = [v for v in (0, 400, 800, 1200, 1600) if v <= width] if width > 800 else np.linspace(0, width, 5).round()
    draw_frame(img, ax, title, (), (), "image column u (px)", "depth (m)")
    for x in xt:
        c = ax.px(np.array([x]), np.array([ax.y_range[0]]))[0]
        text(img, f"{x:g}", (c[0], ax.top + ax.height + 15), 0.38, align="centre")
    for y in (10, 20, 30, 40, 50, 60):
        r = ax.px(np.array([ax.x_range[0]]), np.array([y]))[0]
        text(img, f"{y:g}", (ax.left - 5, r[1] + 4), 0.38, align="right")


def colour_bar(img: np.ndarray, left: int, top: int, height: int, lut: np.ndarray, ticks: list[tuple[float, str]],
               label: str) -> None:
    """A vertical colour bar of ``lut [L, 3]`` (bottom = first) with ``ticks`` (fraction 0..1 up, text)."""
    bar = cv2.resize(np.ascontiguousarray(lut[::-1, None]), (18, height), interpolation=cv2.INTER_NEAREST)
    img[top:top + height, left:left + 18] = bar
    cv2.rectangle(img, (left, top), (left + 18, top + height), (30, 30, 30), 1)
    for frac, s in ticks:
        r = int(round(top + height * (1 - frac)))
        cv2.line(img, (left + 18, r), (left + 23, r), (30, 30, 30), 1)
        text(img, s, (left + 27, r + 4), 0.38)
    text(img, label, (left - 10, top - 12), 0.4)


def grid_canvas(rig: Rig, title: str, *, bar_room: int) -> tuple[np.ndarray, dict[str, Axes]]:
    """A white canvas with one heat-map panel per camera (2 rows x 3) and ``bar_room`` px right of each panel for
    its colour bar; the panels' axes."""
    layout = panel_layout(rig.names)
    rows = 1 + max(r for _, r, _ in layout)
    pw, ph = 470 + bar_room, 330
    img = np.full((50 + rows * ph, 3 * pw + (130 if not bar_room else 0), 3), 255, dtype=np.uint8)
    text(img, title, (img.shape[1] / 2, 28), 0.6, align="centre", thickness=2)
    axes = {c: Axes(c0 * pw + 70, 50 + r * ph + 40, pw - 90 - bar_room, ph - 95, (0.0, float(rig.hw[1])),
                    DEPTH_RANGE) for c, r, c0 in layout}
    return img, axes


def optimal_figure(rig: Rig, grids: dict[str, np.ndarray], frames: int) -> np.ndarray:
    """(a): the best time difference per camera over column x depth, one colour per k, white where none projects."""
    lut = colour_lut(frames)
    img, axes = grid_canvas(rig, bar_room=0, title=f"(a) optimal time difference k (keyframes, 1..{frames}) under "
                            f"straight motion, same-image projections; white: no valid projection")
    for name, ax in axes.items():
        opt = grids["optimal"][rig.names.index(name)]
        colours = np.where((opt > 0)[..., None], lut[np.maximum(opt - 1, 0)], np.uint8(255)).astype(np.uint8)
        heat_panel(img, ax, colours, name, rig.hw[1])
    ticks = sorted({1, *range(4, frames + 1, 4), frames}) if frames > 1 else [1]
    step = 1.0 / frames
    colour_bar(img, img.shape[1] - 105, 90, img.shape[0] - 160, lut,
               [((k - 0.5) * step, str(k)) for k in ticks], "best k")
    return img


def gain_ticks(top: float) -> list[float]:
    """Round gains from x1 up to ``top`` for a log colour bar (x4 always among them when reached)."""
    steps = (1, 4, 10, 100, 1000, 10000, 100000) if top >= 1000 else (1, 2, 4, 10, 20, 50, 100, 200, 500)
    ticks = [v for v in steps if v <= top]
    return ticks if len(ticks) > 2 else sorted({1.0, *(t for t in (1.5, 2, 3, 4) if t <= top), round(top, 1)})


def increase_figure(rig: Rig, grids: dict[str, np.ndarray], frames: int) -> np.ndarray:
    """(b): best-of-T potential over k = 1 per camera (log colours, each camera its own scale as in the paper) with
    the x4 contour in black."""
    lut = colour_lut(256)
    img, axes = grid_canvas(rig, bar_room=70, title=f"(b) best-of-{frames} potential / k = 1 potential (log scale, "
                            f"per camera); black line: x4, the loss from 1/4 to 1/16 features; white: k = 1 does not "
                            f"project")
    for name, ax in axes.items():
        r = grids["increase"][rig.names.index(name)]
        ok = np.isfinite(r)
        hi = np.log10(max(float(r[ok].max()) if ok.any() else 2.0, 1.1))
        level = np.clip(np.log10(np.where(ok, np.maximum(r, 1.0), 1.0)) / hi * 255, 0, 255).astype(int)
        colours = np.where(ok[..., None], lut[level], np.uint8(255)).astype(np.uint8)
        heat_panel(img, ax, colours, name, rig.hw[1])
        draw_contour(img, ax, ok & (r >= 4.0))
        colour_bar(img, ax.left + ax.width + 12, ax.top, ax.height, lut,
                   [(np.log10(v) / hi, f"x{v:g}") for v in gain_ticks(10 ** hi)], "gain")
    return img


def draw_contour(img: np.ndarray, ax: Axes, mask: np.ndarray) -> None:
    """The outline of ``mask [D, U]`` (row 0 = nearest depth) drawn in black over the panel ``ax``."""
    up = cv2.resize(mask[::-1].astype(np.uint8), (ax.width, ax.height), interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(up, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, (0, 0, 0), 2, offset=(ax.left, ax.top))


def percent_figure(table: dict, frames: int, stride: int) -> np.ndarray:
    """(c): percent of centres reaching one pixel against K, per camera, a line per depth band."""
    names = tuple(n for n in table["percent_stride"] if n != "all cameras")
    layout = panel_layout(names)
    rows = 1 + max(r for _, r, _ in layout)
    pw, ph = 430, 330
    img = np.full((80 + rows * ph, 3 * pw, 3), 255, dtype=np.uint8)
    text(img, f"(c) % of GT centres whose projection moves >= 1 px for a {pot.DEPTH_CHANGE:g} m depth change, "
              f"best of K past keyframes (real ego motion)", (img.shape[1] / 2, 26), 0.55, align="centre",
         thickness=2)
    text(img, f"thick: 1 px at stride {stride} (feature pixels); thin: 1 image pixel (full resolution)",
         (img.shape[1] / 2, 50), 0.45, align="centre")
    k = np.arange(1, frames + 1, dtype=np.float64)
    for name, r, c in layout:
        ax = Axes(c * pw + 65, 80 + r * ph + 45, pw - 90, ph - 100, (1.0, float(max(frames, 2))), (0.0, 100.0))
        xt = sorted({1, *range(4, frames + 1, 4), frames})
        draw_frame(img, ax, f"{name} (n = {table['counts'][name]['all']})", xt, (0, 20, 40, 60, 80, 100),
                   "K aggregated past keyframes", "% of centres")
        for (label, colour) in zip(band_names(), BAND_COLOURS):
            for key, width in (("percent_full", 1), ("percent_stride", 3)):
                y = np.array([np.nan if v is None else v for v in table[key][name][label]])
                pts = ax.px(k, y)[np.isfinite(y)]
                if len(pts):
                    cv2.polylines(img, [fixed(pts)], False, colour, width, cv2.LINE_AA, shift=4)
        legend_row(img, [(label, colour) for label, colour in zip(band_names(), BAND_COLOURS)],
                   ax.left + ax.width / 2, ax.top - 8)
    return img
