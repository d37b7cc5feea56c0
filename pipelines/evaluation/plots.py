"""PNG figures of an evaluation, drawn with OpenCV only (matplotlib is not a runtime dependency).

- :func:`pr_figure`: one panel per detection class, its precision-recall curves at the distance thresholds;
- :func:`tp_figure`: one panel per class, a bar per TP error (ATE, ASE, AOE, AVE, AAE);
- :func:`bev_figure`: a top-down view of one sample (BEV frame: x forward = up, y left = left, ego at the
  centre): GT footprints as green outlines (lightly filled), predictions as outlines coloured by score, each box
  with a heading tick (centre -> front edge), 10 m range rings up to 50 m.

Images are BGR ``H x W x 3`` uint8; :func:`write_png` stores one atomically. Footprints are ``[N, 4, 2]`` BEV xy
corners (m) whose first two corners are the front edge (see :func:`bev_footprints`).
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from pipelines.core.contract import atomic_file
from pipelines.core.geometry import apply_transform, box_corners, invert_transform, quat_to_matrix, yaw_of_matrix
from pipelines.evaluation.metrics import TP_METRICS, MetricData

FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 4                      # sub-pixel bits of polyline coordinates
WHITE, BLACK, GRID = (255, 255, 255), (30, 30, 30), (225, 225, 225)
GT_COLOUR = (80, 220, 80)
# BGR, one per distance threshold (0.5, 1, 2, 4 m) and one per TP error.
THRESHOLD_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214))
TP_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148))
TP_SHORT = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}
FOOTPRINT = (3, 2, 6, 7)       # box_corners rows of the bottom face: front-left, front-right, back-right, back-left
PANEL = (300, 340)             # height, width of one class panel
COLUMNS = 5


# ----------------------------------------------------------------------------- primitives
@dataclass(frozen=True)
class Axes:
    """A plot area of an image: data ``(x, y)`` in ``x_range`` x ``y_range`` -> pixel ``(col, row)``."""

    left: int
    top: int
    width: int
    height: int
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    def px(self, x: npt.ArrayLike, y: npt.ArrayLike) -> np.ndarray:
        """Data coordinates ``[N]`` each -> pixel coordinates ``[N, 2]`` float (y grows upwards)."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        col = self.left + (np.asarray(x, dtype=np.float64) - x0) / (x1 - x0) * self.width
        row = self.top + self.height - (np.asarray(y, dtype=np.float64) - y0) / (y1 - y0) * self.height
        return np.stack([col, row], -1)


def fixed(points: np.ndarray) -> np.ndarray:
    """Float pixel coordinates ``[..., 2]`` -> int32 with :data:`SHIFT` fractional bits (for cv2 drawing)."""
    return np.ascontiguousarray(np.round(np.asarray(points) * (1 << SHIFT)), dtype=np.int32)


def text(img: np.ndarray, s: str, org: tuple[float, float], scale: float = 0.45, colour: tuple = BLACK,
         align: str = "left", thickness: int = 1) -> None:
    """Draw ``s`` with its baseline at ``org``; ``align`` left / centre / right about ``org``'s x."""
    (w, _), _ = cv2.getTextSize(s, FONT, scale, thickness)
    dx = {"left": 0, "centre": -w / 2, "right": -w}[align]
    cv2.putText(img, s, (int(round(org[0] + dx)), int(round(org[1]))), FONT, scale, colour, thickness, cv2.LINE_AA)


def vertical_text(img: np.ndarray, s: str, centre: tuple[float, float], scale: float = 0.4) -> None:
    """Dark text ``s`` on a light image, reading bottom to top, centred on ``centre`` (its baseline side right)."""
    (w, h), base = cv2.getTextSize(s, FONT, scale, 1)
    tile: np.ndarray = np.full((h + base + 2, w + 2, 3), 255, dtype=np.uint8)
    cv2.putText(tile, s, (1, h + 1), FONT, scale, BLACK, 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)                # (w + 2) x (h + base + 2)
    r0, c0 = int(centre[1] - tile.shape[0] / 2), int(centre[0] - tile.shape[1])
    region = img[r0:r0 + tile.shape[0], c0:c0 + tile.shape[1]]
    np.minimum(region, tile[:region.shape[0], :region.shape[1]], out=region)


def draw_frame(img: np.ndarray, ax: Axes, title: str, xticks: Iterable[float], yticks: Iterable[float],
               xlabel: str = "", ylabel: str = "") -> None:
    """Grid lines, tick labels, the axes box, axis labels and a title around ``ax``."""
    for x in xticks:
        (c, r0), (_, r1) = ax.px(np.array([x, x]), np.array(ax.y_range))
        cv2.line(img, (int(c), int(r0)), (int(c), int(r1)), GRID, 1)
        text(img, f"{x:g}", (c, ax.top + ax.height + 15), 0.38, align="centre")
    for y in yticks:
        (c0, r), (c1, _) = ax.px(np.array(ax.x_range), np.array([y, y]))
        cv2.line(img, (int(c0), int(r)), (int(c1), int(r)), GRID, 1)
        text(img, f"{y:g}", (ax.left - 5, r + 4), 0.38, align="right")
    cv2.rectangle(img, (ax.left, ax.top), (ax.left + ax.width, ax.top + ax.height), BLACK, 1)
    text(img, title, (ax.left + ax.width / 2, ax.top - 26), 0.5, align="centre", thickness=1)
    if xlabel:
        text(img, xlabel, (ax.left + ax.width / 2, ax.top + ax.height + 31), 0.4, align="centre")
    if ylabel:
        vertical_text(img, ylabel, (ax.left - 30, ax.top + ax.height / 2), 0.4)


def dashed(img: np.ndarray, a: np.ndarray, b: np.ndarray, colour: tuple, dash: float = 6.0) -> None:
    """A dashed straight line from pixel ``a`` to ``b`` (``[2]`` each)."""
    n = max(1, int(np.hypot(*(b - a)) / dash))
    t = np.linspace(0, 1, n + 1)
    pts = a + t[:, None] * (b - a)
    segments = np.stack([pts[:-1:2], pts[1::2]], 1)                       # K x 2 x 2
    cv2.polylines(img, list(fixed(segments)), False, colour, 1, cv2.LINE_AA, shift=SHIFT)


def panel_grid(n: int, title: str) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """A white canvas for ``n`` class panels in rows of :data:`COLUMNS`, with a title; panel origins (x, y)."""
    rows = -(-n // COLUMNS)
    h, w = PANEL
    img = np.full((40 + rows * h, COLUMNS * w, 3), 255, dtype=np.uint8)
    text(img, title, (img.shape[1] / 2, 27), 0.7, align="centre", thickness=2)
    return img, [(i % COLUMNS * w, 40 + i // COLUMNS * h) for i in range(n)]


def panel_axes(origin: tuple[int, int], y_range: tuple[float, float]) -> Axes:
    """The plot area of the class panel at ``origin``."""
    return Axes(origin[0] + 50, origin[1] + 48, PANEL[1] - 70, PANEL[0] - 98, (0.0, 1.0), y_range)


def legend_row(img: np.ndarray, items: Sequence[tuple[str, tuple]], centre_x: float, baseline: float,
               scale: float = 0.38, gap: int = 12) -> None:
    """Coloured labels ``(text, colour)`` side by side, centred on ``centre_x``."""
    widths = [cv2.getTextSize(s, FONT, scale, 1)[0][0] for s, _ in items]
    x = centre_x - (sum(widths) + gap * (len(items) - 1)) / 2
    for (s, colour), w in zip(items, widths):
        text(img, s, (x, baseline), scale, colour)
        x += w + gap


# ----------------------------------------------------------------------------- precision-recall
def pr_figure(data: Mapping[tuple[str, float], MetricData], label_aps: Mapping[str, Mapping[float, float]],
              min_recall: float, min_precision: float, title: str) -> np.ndarray:
    """Precision-recall curves: one panel per class (``label_aps`` order), one curve per threshold.

    ``data[(class, threshold)]`` holds the 101-point curves; the dashed lines mark ``min_recall`` and
    ``min_precision``, the part of the curve that counts for AP. Returns a BGR image.
    """
    img, origins = panel_grid(len(label_aps), title)
    for origin, (name, aps) in zip(origins, label_aps.items()):
        ax = panel_axes(origin, (0.0, 1.0))
        draw_frame(img, ax, f"{name}  AP {np.mean(list(aps.values())):.3f}", (0, 0.5, 1), (0, 0.5, 1),
                   "recall", "precision")
        dashed(img, ax.px(np.array(min_recall), 0.0), ax.px(np.array(min_recall), 1.0), (150, 150, 150))
        dashed(img, ax.px(np.array(0.0), min_precision), ax.px(np.array(1.0), min_precision), (150, 150, 150))
        colours = [THRESHOLD_COLOURS[k % len(THRESHOLD_COLOURS)] for k in range(len(aps))]
        for th, colour in zip(aps, colours):
            md = data[(name, th)]
            cv2.polylines(img, [fixed(ax.px(md.recall, md.precision))], False, colour, 2, cv2.LINE_AA, shift=SHIFT)
        legend_row(img, [(f"{th:g}m {ap:.3f}", c) for (th, ap), c in zip(aps.items(), colours)],
                   ax.left + ax.width / 2, ax.top - 8)
    return img


# ----------------------------------------------------------------------------- TP errors
def tp_axis_max(label_tp_errors: Mapping[str, Mapping[str, float]]) -> float:
    """Shared y extent of the TP-error panels: the largest finite error rounded up to 0.5, within [1, 3]."""
    errors = np.array([e for tp in label_tp_errors.values() for e in tp.values()], dtype=np.float64)
    top = np.nanmax(errors) if np.isfinite(errors).any() else 1.0
    return float(np.clip(np.ceil(top * 2) / 2, 1.0, 3.0))


def tp_figure(label_tp_errors: Mapping[str, Mapping[str, float]], title: str) -> np.ndarray:
    """TP errors at the TP threshold: one panel per class, a labelled bar per error ("n/a" where undefined).

    Bars beyond the shared y extent are cut at the top (their value is still printed). Returns a BGR image.
    """
    ymax = tp_axis_max(label_tp_errors)
    img, origins = panel_grid(len(label_tp_errors), title)
    for origin, (name, tp) in zip(origins, label_tp_errors.items()):
        ax = panel_axes(origin, (0.0, ymax))
        draw_frame(img, ax, name, (), np.arange(0, ymax + 1e-9, 0.5))
        slot = ax.width / len(TP_METRICS)
        for k, metric in enumerate(TP_METRICS):
            err, centre = tp[metric], ax.left + (k + 0.5) * slot
            text(img, TP_SHORT[metric], (centre, ax.top + ax.height + 15), 0.38, align="centre")
            if np.isnan(err):
                text(img, "n/a", (centre, ax.top + ax.height - 5), 0.38, (130, 130, 130), "centre")
                continue
            top = ax.px(np.array(0.0), np.array(min(err, ymax)))[1]
            cv2.rectangle(img, (int(centre - 0.3 * slot), int(top)), (int(centre + 0.3 * slot),
                          ax.top + ax.height), TP_COLOURS[k], -1)
            text(img, f"{err:.2f}", (centre, max(top - 4, ax.top + 12)), 0.36, align="centre")
    return img


# ----------------------------------------------------------------------------- BEV renders
def bev_footprints(translation: np.ndarray, size: np.ndarray, rotation: np.ndarray,
                   ego2global: np.ndarray) -> np.ndarray:
    """Global boxes (``[N, 3]``, ``[N, 3]`` w, l, h, ``[N, 4]`` w, x, y, z) -> BEV-frame footprints ``[N, 4, 2]``.

    ``ego2global [4, 4]`` is the sample's LIDAR_TOP ego pose; corners 0 and 1 are the front edge.
    """
    global2bev = invert_transform(ego2global)
    centre = apply_transform(global2bev, translation)
    yaw = yaw_of_matrix(global2bev[:3, :3] @ quat_to_matrix(rotation))
    return box_corners(centre, size, yaw)[:, FOOTPRINT, :2]


def score_colours(levels: int) -> np.ndarray:
    """``[levels, 3]`` BGR colours for scores 0 .. 1 (plasma, its darkest quarter skipped for contrast)."""
    lut = cv2.applyColorMap(np.linspace(64, 255, levels).astype(np.uint8)[:, None], cv2.COLORMAP_PLASMA)
    return lut[:, 0].astype(int)


def _to_px(xy: np.ndarray, extent: float, size: int) -> np.ndarray:
    """BEV xy ``[..., 2]`` (m) -> image (col, row) ``[..., 2]``: x up, y left, ego at the centre."""
    scale = size / (2 * extent)
    return np.stack([size / 2 - xy[..., 1] * scale, size / 2 - xy[..., 0] * scale], -1)


def _draw_boxes(img: np.ndarray, footprints: np.ndarray, colour: tuple, thickness: int, extent: float) -> None:
    """Closed outlines and heading ticks (centre -> front edge) of footprints ``[N, 4, 2]`` in one colour."""
    if not len(footprints):
        return
    px = _to_px(footprints, extent, img.shape[0])
    ticks = np.stack([px.mean(1), px[:, :2].mean(1)], 1)                  # N x 2 x 2
    cv2.polylines(img, list(fixed(px)), True, colour, thickness, cv2.LINE_AA, shift=SHIFT)
    cv2.polylines(img, list(fixed(ticks)), False, colour, thickness, cv2.LINE_AA, shift=SHIFT)


def _fill_boxes(img: np.ndarray, footprints: np.ndarray, colour: tuple, alpha: float, extent: float) -> None:
    """Footprints ``[N, 4, 2]`` filled with ``colour`` at opacity ``alpha``, in place."""
    if not len(footprints):
        return
    layer = img.copy()
    cv2.fillPoly(layer, list(fixed(_to_px(footprints, extent, img.shape[0]))), colour, cv2.LINE_AA, shift=SHIFT)
    cv2.addWeighted(layer, alpha, img, 1 - alpha, 0, dst=img)


def _draw_rings(img: np.ndarray, extent: float, step: float = 10.0, last: float = 50.0) -> None:
    """Range rings every ``step`` m up to ``last`` m (labelled), axes through the ego, the ego car."""
    size = img.shape[0]
    centre, scale = (size // 2, size // 2), size / (2 * extent)
    for r in np.arange(step, last + 1e-9, step):
        cv2.circle(img, centre, int(round(r * scale)), (90, 90, 90) if r < last else (140, 140, 140), 1, cv2.LINE_AA)
        text(img, f"{r:g} m", (size / 2 + 4, size / 2 + r * scale - 4), 0.38, (150, 150, 150))
    cv2.line(img, (size // 2, 0), (size // 2, size), (60, 60, 60), 1)
    cv2.line(img, (0, size // 2), (size, size // 2), (60, 60, 60), 1)
    ego = np.array([[[2.4, 0.9], [2.4, -0.9], [-2.4, -0.9], [-2.4, 0.9]]])
    _draw_boxes(img, ego, WHITE, 2, extent)


def _draw_legend(img: np.ndarray, colours: np.ndarray) -> None:
    """GT swatch and a score colour bar in the bottom-left corner."""
    h = img.shape[0]
    cv2.rectangle(img, (12, h - 58), (32, h - 46), GT_COLOUR, 2)
    text(img, "ground truth", (40, h - 46), 0.42, WHITE)
    bar: np.ndarray = np.repeat(colours[None].astype(np.uint8), 12, axis=0)  # 12 x L x 3
    bar = cv2.resize(bar, (160, 12), interpolation=cv2.INTER_NEAREST)
    img[h - 32:h - 20, 12:172] = bar
    text(img, "prediction score", (180, h - 21), 0.42, WHITE)
    for s in (0.0, 0.5, 1.0):
        text(img, f"{s:g}", (12 + 160 * s, h - 6), 0.36, WHITE, "centre")


def bev_figure(gt: np.ndarray, pred: np.ndarray, score: np.ndarray, title: str, extent: float = 55.0,
               size: int = 800, levels: int = 32) -> np.ndarray:
    """Top-down render of one sample: GT footprints ``[G, 4, 2]``, predicted ones ``[P, 4, 2]`` with ``score [P]``.

    The view spans ``[-extent, extent]`` m around the ego (x up, y left). Predictions are drawn from the lowest
    score up, in ``levels`` colours, on top of the thicker GT outlines. Returns a ``size x size`` BGR image.
    """
    img = np.full((size, size, 3), 24, dtype=np.uint8)
    _draw_rings(img, extent)
    _fill_boxes(img, gt, GT_COLOUR, 0.35, extent)
    _draw_boxes(img, gt, GT_COLOUR, 1, extent)
    colours = score_colours(levels)
    level = np.clip((np.asarray(score) * levels).astype(int), 0, levels - 1)
    for k in np.unique(level):
        _draw_boxes(img, pred[level == k], tuple(int(c) for c in colours[k]), 2, extent)
    text(img, title, (12, 24), 0.5, WHITE)
    _draw_legend(img, colours)
    return img


# ----------------------------------------------------------------------------- files
def write_png(path: str | Path, img: np.ndarray) -> Path:
    """Encode ``img`` (BGR) as PNG at ``path``, atomically; returns the path."""
    ok, blob = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    with atomic_file(path) as tmp:
        tmp.write_bytes(blob.tobytes())
    return Path(path)


# ----------------------------------------------------------------------------- training curves
LINE_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140))
HELD_OUT = (("mean_ap", "mAP"), ("nd_score", "NDS"), ("trans_err", "mATE"))
CURVE_PANEL = (380, 560)      # height, width of one training-curve panel


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering ``[lo, hi]``."""
    span = max(hi - lo, 1e-12)
    step = 10 ** np.floor(np.log10(span / n))
    step *= min((m for m in (1, 2, 5, 10) if span / (step * m) <= n), default=10)
    return [float(v) for v in np.arange(np.ceil(lo / step) * step, hi + step / 2, step) if v <= hi + 1e-9 * span]


def curve_panel(img: np.ndarray, origin: tuple[int, int], series: Mapping[str, tuple[np.ndarray, np.ndarray]],
                title: str, ylabel: str, *, log_y: bool = False, y_range: tuple[float, float] | None = None) -> None:
    """Lines of ``series`` (name -> steps ``[K]``, values ``[K]``) in one labelled panel at ``origin`` (x, y);
    ``log_y``: log10 values, ticks labelled with the values themselves."""
    xs = np.concatenate([s for s, _ in series.values()])
    ys = {k: np.log10(np.clip(v, 1e-6, None)) if log_y else np.asarray(v, np.float64) for k, (_, v) in series.items()}
    finite = np.concatenate([y[np.isfinite(y)] for y in ys.values()] + [np.zeros(0)])
    lo, hi = y_range or ((float(finite.min()), float(finite.max()) + 1e-9) if len(finite) else (0.0, 1.0))
    ax = Axes(origin[0] + 70, origin[1] + 50, CURVE_PANEL[1] - 100, CURVE_PANEL[0] - 110,
              (float(xs.min()), max(float(xs.max()), float(xs.min()) + 1)), (lo, hi if hi > lo else lo + 1))
    yt = nice_ticks(*ax.y_range)
    draw_frame(img, ax, title, nice_ticks(*ax.x_range), yt, xlabel="step", ylabel="" if log_y else ylabel)
    if log_y:  # relabel the log ticks with values
        img[ax.top - 12:ax.top + ax.height + 8, ax.left - 50:ax.left - 2] = 255
        for y in yt:
            text(img, f"{10 ** y:.3g}", (ax.left - 5, ax.px(np.array([ax.x_range[0]]), np.array([y]))[0, 1] + 4), 0.38,
                 align="right")
        vertical_text(img, ylabel, (ax.left - 50, ax.top + ax.height / 2), 0.4)
    for j, (name, (steps, _)) in enumerate(series.items()):
        pts = ax.px(steps, ys[name])[np.isfinite(ys[name])]
        colour = LINE_COLOURS[j % len(LINE_COLOURS)]
        cv2.polylines(img, [fixed(pts)], False, colour, 2, cv2.LINE_AA, shift=SHIFT)
        for p in pts if len(pts) < 40 else ():
            cv2.circle(img, tuple(fixed(p)), 3 << SHIFT, colour, -1, cv2.LINE_AA, shift=SHIFT)
    legend_row(img, [(n, LINE_COLOURS[j % len(LINE_COLOURS)]) for j, n in enumerate(series)],
               ax.left + ax.width / 2, ax.top - 8)


def training_figure(records: Sequence[Mapping]) -> np.ndarray:
    """Training curves of a JSONL log: every ``loss*`` series (log scale) and, when the log has held-out
    evaluations (``{"step", "eval": {...}}`` records), mAP, NDS and mATE against the step."""
    losses = [r for r in records if "eval" not in r]
    evals = [r for r in records if "eval" in r]
    keys = sorted({k for r in losses for k in r if k.startswith("loss")})
    img = np.full((CURVE_PANEL[0], CURVE_PANEL[1] * (2 if evals else 1), 3), 255, dtype=np.uint8)
    steps = np.array([r["step"] for r in losses], np.float64)
    curve_panel(img, (0, 0), {k: (steps, np.array([r.get(k, np.nan) for r in losses], np.float64)) for k in keys},
                "training losses", "loss (log scale)", log_y=True)
    if evals:
        es = np.array([r["step"] for r in evals], np.float64)
        series = {label: (es, np.array([r["eval"].get(k, np.nan) for r in evals], np.float64)) for k, label in HELD_OUT}
        top = max([1.0] + [float(np.nanmax(v)) * 1.1 for _, v in series.values() if np.isfinite(v).any()])
        curve_panel(img, (CURVE_PANEL[1], 0), series, "held-out split", "score / error (m)", y_range=(0.0, top))
    return img


def write_training_curves(log_path: Path, png_path: Path) -> Path:
    """The training curves of a JSONL training log (:func:`training_figure`) as a PNG at ``png_path``."""
    records = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    return write_png(png_path, training_figure(records))
