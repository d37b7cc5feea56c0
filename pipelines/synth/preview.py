"""A contact sheet of one keyframe, drawn from the written dataset (tables, JPEGs, point cloud, map PNG).

Left: the six cameras in the nuScenes layout (FRONT_LEFT FRONT FRONT_RIGHT / BACK_LEFT BACK BACK_RIGHT),
each resized to ``TILE`` with its GT boxes projected. Right: a bird's-eye view in the keyframe's ego frame
(x forward = up): the map mask, the LiDAR points, the GT boxes (class colours, heading ticks) and the
ego path of the whole scene.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipelines.core.contract import StageError
from pipelines.core.geometry import apply_transform, box_corners, invert_transform, make_transform, quat_to_yaw
from pipelines.core.vocabulary import CAMERA_LAYOUT, CATEGORY_TO_DETECTION, LIDAR

TILE = (480, 270)                 # camera tile width, height (px)
BEV_SIZE = 540                    # BEV panel side (px)
BEV_RANGE = 60.0                  # metres from the ego to the panel edge
MAP_RES = 0.1                     # metres per map-mask pixel (nuScenes)
LAYOUT = CAMERA_LAYOUT
COLOURS = {  # BGR per detection class
    "car": (255, 158, 0), "truck": (80, 127, 255), "bus": (60, 20, 220), "trailer": (0, 140, 255),
    "construction_vehicle": (0, 215, 255), "pedestrian": (230, 0, 0), "motorcycle": (193, 182, 255),
    "bicycle": (255, 0, 255), "traffic_cone": (50, 205, 50), "barrier": (180, 180, 180), "": (130, 130, 130),
}
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _load(root: Path, name: str) -> list[dict]:
    path = root / f"{name}.json"
    if not path.is_file():
        raise StageError(f"{path}: table missing; regenerate the dataset with `sfcli synth`")
    return json.loads(path.read_text())


def _pose(rec: dict) -> np.ndarray:
    return make_transform(np.array(rec["translation"]), np.array(rec["rotation"]))


def write_preview(dataroot: Path, version: str, png_path: Path, sample_index: int = 0) -> Path:
    """Draw keyframe ``sample_index`` (in sample-table order) of ``dataroot/version`` into ``png_path``."""
    dataroot, root = Path(dataroot), Path(dataroot) / version
    t = {n: _load(root, n) for n in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                                     "sample_annotation", "instance", "category", "scene", "map")}
    if not 0 <= sample_index < len(t["sample"]):
        raise StageError(f"{root / 'sample.json'}: no sample {sample_index} (there are {len(t['sample'])})")
    sample = t["sample"][sample_index]
    by_token = {n: {r["token"]: r for r in t[n]} for n in t}
    channel = {cs["token"]: by_token["sensor"][cs["sensor_token"]]["channel"] for cs in t["calibrated_sensor"]}
    data = {channel[sd["calibrated_sensor_token"]]: sd for sd in t["sample_data"]
            if sd["sample_token"] == sample["token"] and sd["is_key_frame"]}
    boxes = _boxes(t, by_token, sample["token"])
    rows = [np.concatenate([_camera_tile(dataroot, data, by_token, ch, boxes) for ch in row], 1) for row in LAYOUT]
    bev = _bev(dataroot, t, by_token, data, sample, boxes, channel)
    sheet = np.concatenate([np.concatenate(rows, 0), bev], 1)
    scene = by_token["scene"][sample["scene_token"]]
    cv2.putText(sheet, f"{scene['name']}  sample {sample_index}  t={sample['timestamp']}", (8, 22),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png_path), sheet):
        raise StageError(f"{png_path}: could not write the preview PNG")
    return png_path


def _boxes(t: dict, by_token: dict, sample_token: str) -> list[tuple[np.ndarray, str]]:
    """Corners ``[8, 3]`` (global) and detection class ('' for others) of the sample's annotations."""
    out = []
    for ann in t["sample_annotation"]:
        if ann["sample_token"] != sample_token:
            continue
        inst = by_token["instance"][ann["instance_token"]]
        name = by_token["category"][inst["category_token"]]["name"]
        yaw = quat_to_yaw(np.array(ann["rotation"]))
        out.append((box_corners(np.array(ann["translation"]), np.array(ann["size"]), yaw),
                    CATEGORY_TO_DETECTION.get(name, "")))
    return out


def _camera_tile(dataroot: Path, data: dict, by_token: dict, ch: str, boxes: list) -> np.ndarray:
    """One camera JPEG, resized to TILE, with the boxes projected through its own ego pose."""
    if ch not in data:
        raise StageError(f"sample_data: no keyframe record for {ch}")
    sd = data[ch]
    img = cv2.imread(str(dataroot / sd["filename"]))
    if img is None or img.shape[:2] != (sd["height"], sd["width"]):
        raise StageError(f"{dataroot / sd['filename']}: missing, unreadable or not {sd['width']}x{sd['height']}")
    cs = by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]
    global2cam = invert_transform(_pose(by_token["ego_pose"][sd["ego_pose_token"]]) @ _pose(cs))
    k = np.array(cs["camera_intrinsic"]) * np.array([[TILE[0] / sd["width"]], [TILE[1] / sd["height"]], [1.0]])
    tile = cv2.resize(img, TILE, interpolation=cv2.INTER_AREA)
    for corners, cls in boxes:
        _draw_box(tile, apply_transform(global2cam, corners), k, COLOURS[cls])
    cv2.putText(tile, ch, (6, TILE[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def _draw_box(img: np.ndarray, corners_cam: np.ndarray, k: np.ndarray, colour: tuple) -> None:
    """Draw the 12 edges of a camera-frame box, clipped at a near plane (front face thicker)."""
    near = 0.2
    for n, (a, b) in enumerate(_EDGES):
        p, q = corners_cam[a].copy(), corners_cam[b].copy()
        if p[2] < near and q[2] < near:
            continue
        if p[2] < near:
            p = q + (p - q) * (q[2] - near) / (q[2] - p[2])
        elif q[2] < near:
            q = p + (q - p) * (p[2] - near) / (p[2] - q[2])
        uv = np.stack([p, q]) @ k.T
        uv = uv[:, :2] / uv[:, 2:]
        if np.abs(uv).max() > 1e5:
            continue
        pt = [tuple(int(round(c)) for c in x) for x in uv]
        cv2.line(img, pt[0], pt[1], colour, 2 if n < 4 else 1, cv2.LINE_AA)


def _bev(dataroot: Path, t: dict, by_token: dict, data: dict, sample: dict, boxes: list, channel: dict) -> np.ndarray:
    """Bird's-eye panel in the ego frame of the sample's LIDAR_TOP."""
    lidar = data.get(LIDAR)
    if lidar is None:
        raise StageError(f"sample_data: no {LIDAR} keyframe for sample {sample['token']}")
    ego2global = _pose(by_token["ego_pose"][lidar["ego_pose_token"]])
    global2ego = invert_transform(ego2global)
    s = BEV_SIZE / (2 * BEV_RANGE)
    c = BEV_SIZE / 2
    def to_px(p):  # x up, y left
        return np.stack([c - p[..., 1] * s, c - p[..., 0] * s], -1)

    panel = _map_background(dataroot, t, by_token, sample, ego2global, s, c)
    path = dataroot / lidar["filename"]
    if not path.is_file():
        raise StageError(f"{path}: LiDAR file missing")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    cs = by_token["calibrated_sensor"][lidar["calibrated_sensor_token"]]
    px = np.round(to_px(apply_transform(_pose(cs), pts[:, :3].astype(np.float64)))).astype(np.int64)
    ok = (px >= 0).all(1) & (px < BEV_SIZE).all(1)
    panel[px[ok, 1], px[ok, 0]] = (200, 200, 200)
    for corners, cls in boxes:
        local = apply_transform(global2ego, corners)
        poly = np.round(to_px(local[[0, 1, 5, 4], :2]) * 8).astype(np.int32)   # bottom face, fixed point
        cv2.polylines(panel, [poly], True, COLOURS[cls], 1, cv2.LINE_AA, shift=3)
        centre, front = local[:, :2].mean(0), local[[0, 1], :2].mean(0)
        a, b = (np.round(to_px(np.stack([centre, front])))).astype(int)
        cv2.line(panel, tuple(a), tuple(b), COLOURS[cls], 1, cv2.LINE_AA)
    _ego_path(panel, t, by_token, sample, global2ego, to_px, channel)
    for i, (name, col) in enumerate(COLOURS.items()):
        cv2.putText(panel, name or "other", (6, 40 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
    return panel


def _map_background(dataroot: Path, t: dict, by_token: dict, sample: dict, ego2global: np.ndarray,
                    s: float, c: float) -> np.ndarray:
    """The scene's map mask (0.1 m per pixel, row 0 at the top) warped into the panel."""
    log_token = by_token["scene"][sample["scene_token"]]["log_token"]
    rec = next((m for m in t["map"] if log_token in m["log_tokens"]), None)
    if rec is None:
        raise StageError(f"map: no map record lists log {log_token}")
    mask = cv2.imread(str(dataroot / rec["filename"]), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise StageError(f"{dataroot / rec['filename']}: map PNG missing or unreadable")
    b_mat = np.array([[0.0, -1.0 / s], [-1.0 / s, 0.0]])          # panel (u, v) -> ego (x, y)
    b_off = np.array([c / s, c / s])
    r2, t2 = ego2global[:2, :2], ego2global[:2, 3]
    lin, off = r2 @ b_mat / MAP_RES, (r2 @ b_off + t2) / MAP_RES
    m = np.array([[lin[0, 0], lin[0, 1], off[0]], [-lin[1, 0], -lin[1, 1], mask.shape[0] - off[1]]])
    warped = cv2.warpAffine(mask, m, (BEV_SIZE, BEV_SIZE), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    panel = np.full((BEV_SIZE, BEV_SIZE, 3), 25, dtype=np.uint8)
    panel[warped > 0] = (70, 70, 70)
    return panel


def _ego_path(panel: np.ndarray, t: dict, by_token: dict, sample: dict, global2ego: np.ndarray, to_px,
              channel: dict) -> None:
    """The scene's LIDAR_TOP ego positions as a polyline, the current one as a filled triangle."""
    keys = [sd for sd in t["sample_data"] if sd["is_key_frame"] and channel[sd["calibrated_sensor_token"]] == LIDAR
            and by_token["sample"][sd["sample_token"]]["scene_token"] == sample["scene_token"]]
    keys.sort(key=lambda sd: sd["timestamp"])
    xyz = np.array([by_token["ego_pose"][sd["ego_pose_token"]]["translation"] for sd in keys])
    px = np.round(to_px(apply_transform(global2ego, xyz)) * 8).astype(np.int32)
    cv2.polylines(panel, [px], False, (0, 255, 255), 1, cv2.LINE_AA, shift=3)
    for p in px:
        cv2.circle(panel, tuple(int(v) for v in p), 16, (0, 255, 255), -1, cv2.LINE_AA, shift=3)
    c = BEV_SIZE // 2
    cv2.fillConvexPoly(panel, np.array([[c, c - 9], [c - 5, c + 5], [c + 5, c + 5]], np.int32), (0, 255, 255))
