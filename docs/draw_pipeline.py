"""Draw the sfcli pipeline (stages, the stores and checkpoints between them) as ``docs/pipeline.png``.

``python docs/draw_pipeline.py [OUT]`` (numpy + OpenCV only). Layout: one column per stage, left to right in run
order; each stage's box sits above the store it writes. What a stage reads arrives on a coloured lane: the lane
leaves the bottom of its store, runs right under the store row and rises into the reading stage's left edge through
the gap before that stage's column. Lanes of stores further right run higher, and inside a gap the higher lane rises
furthest left into the top entry, so that lanes cross only where they must.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

Colour = tuple[int, int, int]  # BGR

WIDTH = 1400
COLUMNS = 7
COL_W = WIDTH // COLUMNS           # 200 px per stage column
BOX_W = 156                        # stage and store boxes; the rest of the column is the gap lanes rise in
GAP = COL_W - BOX_W
MARGIN = 10                        # the last box ends MARGIN px before the right edge
STAGE_Y, STAGE_H = 118, 96
STORE_Y, STORE_H = 262, 62
LANE_TOP, LANE_STEP = 364, 22      # y of the highest lane, spacing between lanes
FONT = cv2.FONT_HERSHEY_SIMPLEX
INK: Colour = (40, 40, 40)

STAGE_FILL: Colour = (236, 206, 160)      # light blue
STORE_FILL: Colour = (222, 222, 222)      # grey: zarr stores
CKPT_FILL: Colour = (170, 226, 250)       # light yellow: checkpoints
FOLDER_FILL: Colour = (190, 232, 190)     # light green: dataset root and eval folder


@dataclass(frozen=True)
class Node:
    """A box: its column, its text lines (first one bold) and its fill."""

    key: str
    column: int
    lines: tuple[str, ...]
    fill: Colour

    @property
    def x(self) -> int:
        return self.column * COL_W + GAP - MARGIN

    def rect(self, y: int, h: int) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) of the box when drawn at height ``y`` with height ``h``."""
        return self.x, y, self.x + BOX_W, y + h


@dataclass(frozen=True)
class Lane:
    """A store's outgoing lane: its colour and the columns of the stages reading it."""

    store: str
    colour: Colour
    readers: tuple[int, ...]
    legend: str


STAGES: tuple[Node, ...] = (
    Node("synth", 0, ("synth", "synthetic world", "(optional)"), STAGE_FILL),
    Node("ingest", 1, ("ingest", "tables -> store"), STAGE_FILL),
    Node("train-encoder", 2, ("train", "--stage encoder", "phase 1"), STAGE_FILL),
    Node("features", 3, ("features", "frozen encoder", "per keyframe"), STAGE_FILL),
    Node("costvolume", 4, ("costvolume", "--frames T", "BEV history"), STAGE_FILL),
    Node("train", 5, ("train", "--stage fusion", "phase 2"), STAGE_FILL),
    Node("eval", 6, ("eval", "nuScenes metric"), STAGE_FILL),
)

STORES: tuple[Node, ...] = (
    Node("dataset", 0, ("dataset root", "nuScenes layout"), FOLDER_FILL),
    Node("ingest.zarr", 1, ("ingest.zarr", "zarr store"), STORE_FILL),
    Node("encoder.pt", 2, ("encoder.pt", "checkpoint"), CKPT_FILL),
    Node("features.zarr", 3, ("features.zarr", "zarr store"), STORE_FILL),
    Node("costvolume", 4, ("costvolume-T.zarr", "zarr store"), STORE_FILL),
    Node("fusion.pt", 5, ("fusion.pt", "checkpoint"), CKPT_FILL),
    Node("eval", 6, ("eval/", "metrics, plots"), FOLDER_FILL),
)

LANES: tuple[Lane, ...] = (  # highest lane first: stores further right
    Lane("fusion.pt", (60, 60, 200), (6,),
         "fusion.pt: FusionDetector weights (stage id 'fusion') -> eval"),
    Lane("costvolume", (40, 140, 40), (5, 6),
         "costvolume-T.zarr: volume [N, T+1, C, H, W] float16, ages [N, T+1] -> train (phase 2), eval"),
    Lane("features.zarr", (150, 60, 150), (4,),
         "features.zarr: context [N, 6, C, h, w], depth probabilities [N, 6, D, h, w], ida -> costvolume"),
    Lane("encoder.pt", (0, 130, 220), (3, 4, 5),
         "encoder.pt: EncoderModel weights -> features (encoder.*), costvolume (bev_layers.*), train (--init)"),
    Lane("ingest.zarr", (160, 90, 20), (2, 3, 4, 5, 6),
         "ingest.zarr: scene order, calibration, poses, cam2bev, GT boxes, LiDAR depth -> every later stage"),
    Lane("dataset", (110, 110, 110), (1, 2, 3),
         "dataset root: the 13 tables -> ingest; camera images -> train --stage encoder, features"),
)


# ----------------------------------------------------------------------------- primitives
def rounded_box(img: np.ndarray, rect: tuple[int, int, int, int], fill: Colour, radius: int = 10) -> None:
    """A filled rectangle with rounded corners and a dark outline."""
    x0, y0, x1, y1 = rect
    for colour, thickness in ((fill, -1), (INK, 2)):
        if thickness < 0:
            cv2.rectangle(img, (x0 + radius, y0), (x1 - radius, y1), colour, -1)
            cv2.rectangle(img, (x0, y0 + radius), (x1, y1 - radius), colour, -1)
        else:
            for a, b in (((x0 + radius, y0), (x1 - radius, y0)), ((x0 + radius, y1), (x1 - radius, y1)),
                         ((x0, y0 + radius), (x0, y1 - radius)), ((x1, y0 + radius), (x1, y1 - radius))):
                cv2.line(img, a, b, colour, thickness, cv2.LINE_AA)
        for cx, cy, start in ((x0 + radius, y0 + radius, 180), (x1 - radius, y0 + radius, 270),
                              (x1 - radius, y1 - radius, 0), (x0 + radius, y1 - radius, 90)):
            cv2.ellipse(img, (cx, cy), (radius, radius), 0, start, start + 90, colour, thickness, cv2.LINE_AA)


def text_width(text: str, scale: float, thickness: int) -> int:
    """Pixel width of ``text`` in the Hershey simplex font."""
    return cv2.getTextSize(text, FONT, scale, thickness)[0][0]


def centred_lines(img: np.ndarray, rect: tuple[int, int, int, int], lines: tuple[str, ...]) -> None:
    """Write ``lines`` centred in ``rect``: the first larger and bold, the others smaller."""
    x0, y0, x1, y1 = rect
    styles = [(0.62, 2)] + [(0.46, 1)] * (len(lines) - 1)
    heights = [int(22 * s / 0.46) if i == 0 else 20 for i, (s, _) in enumerate(styles)]
    y = (y0 + y1) // 2 - sum(heights) // 2
    for text, (scale, thick), h in zip(lines, styles, heights):
        y += h
        while text_width(text, scale, thick) > x1 - x0 - 12:  # shrink a long label to fit its box
            scale -= 0.02
        w = text_width(text, scale, thick)
        cv2.putText(img, text, ((x0 + x1 - w) // 2, y - 5), FONT, scale, INK, thick, cv2.LINE_AA)


def arrow_head(img: np.ndarray, tip: tuple[int, int], direction: tuple[int, int], colour: Colour,
               size: int = 9) -> None:
    """A filled triangular head with its tip at ``tip`` pointing along the unit axis ``direction``."""
    dx, dy = direction
    tx, ty = tip
    back = (tx - dx * size, ty - dy * size)
    side = (-dy * size // 2, dx * size // 2)
    pts = np.array([tip, (back[0] + side[0], back[1] + side[1]), (back[0] - side[0], back[1] - side[1])], np.int32)
    cv2.fillConvexPoly(img, pts, colour, cv2.LINE_AA)


def path(img: np.ndarray, points: list[tuple[int, int]], colour: Colour, thickness: int = 2) -> None:
    """An orthogonal polyline through ``points``."""
    cv2.polylines(img, [np.array(points, np.int32)], False, colour, thickness, cv2.LINE_AA)


# ----------------------------------------------------------------------------- the drawing
def lane_y(index: int) -> int:
    """y of lane ``index`` (0 = the highest)."""
    return LANE_TOP + index * LANE_STEP


def entries(column: int) -> list[tuple[int, int]]:
    """Per lane entering the stage of ``column`` (highest lane first): (x of its rise in the gap, entry y)."""
    readers = [i for i, lane in enumerate(LANES) if column in lane.readers]
    n = len(readers)
    gap_x0 = column * COL_W - MARGIN   # the previous box's right edge
    step = (GAP - 10) // max(n, 1)
    ys = [STAGE_Y + STAGE_H * (k + 1) // (n + 1) for k in range(n)]
    return [(gap_x0 + 4 + k * step, ys[k]) for k in range(n)]


def draw_lanes(img: np.ndarray) -> None:
    """Every lane: down from its store, along under the store row, up into each reading stage."""
    store_x = {s.key: s.x + BOX_W // 2 for s in STORES}
    for i, lane in enumerate(LANES):
        y = lane_y(i)
        x_start = store_x[lane.store]
        rises = []
        for col in lane.readers:
            slot = [j for j, other in enumerate(LANES) if col in other.readers].index(i)
            rises.append(entries(col)[slot])
        path(img, [(x_start, STORE_Y + STORE_H), (x_start, y), (rises[-1][0], y)], lane.colour)
        for k, (x, entry_y) in enumerate(rises):
            stage_left = STAGES[lane.readers[k]].x
            path(img, [(x, y), (x, entry_y), (stage_left - 2, entry_y)], lane.colour)
            arrow_head(img, (stage_left, entry_y), (1, 0), lane.colour)
            if k < len(rises) - 1:
                cv2.circle(img, (x, y), 4, lane.colour, -1, cv2.LINE_AA)


def draw_writes(img: np.ndarray) -> None:
    """Each stage's arrow down into the store or checkpoint it writes."""
    for stage in STAGES:
        x = stage.x + BOX_W // 2
        cv2.line(img, (x, STAGE_Y + STAGE_H), (x, STORE_Y - 8), INK, 2, cv2.LINE_AA)
        arrow_head(img, (x, STORE_Y - 1), (0, 1), INK)
    cv2.putText(img, "writes", (STAGES[0].x + BOX_W // 2 + 8, (STAGE_Y + STAGE_H + STORE_Y) // 2 + 5), FONT, 0.42,
                INK, 1, cv2.LINE_AA)


def draw_phases(img: np.ndarray) -> None:
    """Brackets above the stage row naming what each group of stages does."""
    groups = (("data", 0, 1), ("phase 1: images -> per-frame BEV", 2, 3), ("long-term history", 4, 4),
              ("phase 2: fusion + detection", 5, 6))
    for name, first, last in groups:
        x0, x1 = STAGES[first].x, STAGES[last].x + BOX_W
        y = STAGE_Y - 16
        path(img, [(x0, y + 8), (x0, y), (x1, y), (x1, y + 8)], (120, 120, 120), 1)
        w = text_width(name, 0.5, 1)
        cv2.putText(img, name, ((x0 + x1 - w) // 2, y - 8), FONT, 0.5, INK, 1, cv2.LINE_AA)


def draw_legend(img: np.ndarray, top: int) -> None:
    """One line per lane (colour, store, contents -> readers) and the box kinds."""
    x = 40
    cv2.putText(img, "What each later stage reads:", (x, top), FONT, 0.55, INK, 1, cv2.LINE_AA)
    for i, lane in enumerate(reversed(LANES)):
        y = top + 28 + i * 26
        cv2.line(img, (x, y - 5), (x + 40, y - 5), lane.colour, 3, cv2.LINE_AA)
        cv2.putText(img, lane.legend, (x + 54, y), FONT, 0.5, INK, 1, cv2.LINE_AA)
    y = top + 28 + len(LANES) * 26 + 14
    kx = x
    for label, fill in (("stage (sfcli command)", STAGE_FILL), ("zarr store", STORE_FILL),
                        ("checkpoint", CKPT_FILL), ("folder", FOLDER_FILL)):
        rounded_box(img, (kx, y - 16, kx + 34, y + 6), fill, radius=5)
        cv2.putText(img, label, (kx + 44, y), FONT, 0.5, INK, 1, cv2.LINE_AA)
        kx += 44 + text_width(label, 0.5, 1) + 40


def draw() -> np.ndarray:
    """The whole figure as a BGR image."""
    legend_top = lane_y(len(LANES) - 1) + 56
    height = legend_top + 28 + len(LANES) * 26 + 40
    img = np.full((height, WIDTH, 3), 255, np.uint8)
    title = "sfcli: stages (blue) write stores and checkpoints; coloured lanes carry what later stages read"
    cv2.putText(img, title, (40, 42), FONT, 0.7, INK, 2, cv2.LINE_AA)
    draw_phases(img)
    draw_lanes(img)
    draw_writes(img)
    for stage in STAGES:
        rounded_box(img, stage.rect(STAGE_Y, STAGE_H), stage.fill)
        centred_lines(img, stage.rect(STAGE_Y, STAGE_H), stage.lines)
    for store in STORES:
        rounded_box(img, store.rect(STORE_Y, STORE_H), store.fill)
        centred_lines(img, store.rect(STORE_Y, STORE_H), store.lines)
    draw_legend(img, legend_top)
    return img


def main(argv: list[str]) -> int:
    """Write the figure to ``argv[0]`` (default: ``pipeline.png`` beside this script)."""
    out = Path(argv[0]) if argv else Path(__file__).with_name("pipeline.png")
    if not cv2.imwrite(str(out), draw()):
        raise SystemExit(f"{out}: could not write the image")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
