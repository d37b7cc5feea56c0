"""Writing the synthetic world as a nuScenes dataset: the 13 tables, JPEGs, LIDAR_TOP ``.pcd.bin``, maps, splits.

Layout under the output directory (as in nuScenes)::

    <version>/{attribute,calibrated_sensor,...,visibility}.json, <version>/splits.json
    samples/CAM_*/<log>__CAM_*__<timestamp>.jpg, samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin
    sweeps/CAM_*/...jpg (camera sweeps between keyframes, if cfg.sweeps > 0), maps/<map token>.png

Each scene is its own log with its own map. Every sample_data record has its own ego_pose at its own
timestamp; annotations are boxes in the global frame at the LIDAR_TOP (= sample) timestamp.
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import itertools
import json
import multiprocessing
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipelines.core.config import SynthConfig
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import apply_transform, make_transform, points_in_boxes, quat_to_yaw, yaw_to_quat
from pipelines.core.vocabulary import ATTRIBUTES, CAMERAS, CATEGORIES, LIDAR, MOVING_SPEED, VISIBILITY
from pipelines.data.rig import Rig, load_rig
from pipelines.data.splits import VERSION_SPLITS, official_splits
from pipelines.synth import ground
from pipelines.synth.render import render_camera, render_lidar
from pipelines.synth.world import Thing, World, build_world, scene_time, sensor_timestamps

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
ANNOTATION_RANGE = 70.0           # objects within this distance of the ego are annotated (m)
_VISIBILITY_DESC = {"1": "visibility of whole object is between 0 and 40%",
                    "2": "visibility of whole object is between 40 and 60%",
                    "3": "visibility of whole object is between 60 and 80%",
                    "4": "visibility of whole object is between 80 and 100%"}
_VEHICLES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy", "vehicle.trailer",
             "vehicle.construction")


def token(seed: int, *parts: object) -> str:
    """Deterministic 32-hex-digit token of a record."""
    return hashlib.md5("/".join(str(p) for p in (seed,) + parts).encode()).hexdigest()


def check_config(cfg: SynthConfig) -> None:
    """Reject settings the generator cannot honour (one line naming the field)."""
    rules = [
        ("scenes", cfg.scenes >= 1, "must be at least 1"),
        ("val_scenes", 0 <= cfg.val_scenes <= cfg.scenes, "must be between 0 and scenes"),
        ("keyframes", cfg.keyframes >= 1, "must be at least 1"),
        ("image_scale", 0.02 <= cfg.image_scale <= 2.0, "must be in [0.02, 2]"),
        ("sweeps", cfg.sweeps >= 0, "must be >= 0"),
        ("jpeg_quality", 1 <= cfg.jpeg_quality <= 100, "must be in [1, 100]"),
        ("lidar_beams", cfg.lidar_beams >= 2, "must be at least 2"),
        ("lidar_azimuths", cfg.lidar_azimuths >= 8, "must be at least 8"),
        ("objects", cfg.objects >= 0, "must be >= 0"),
        ("distractors", cfg.distractors >= 0, "must be >= 0"),
        ("structures", cfg.structures >= 0, "must be >= 0"),
        ("moving_fraction", 0.0 <= cfg.moving_fraction <= 1.0, "must be in [0, 1]"),
        ("speed_min", 0.5 <= cfg.speed_min <= cfg.speed_max, "must be >= 0.5 and <= speed_max"),
        ("speed_max", cfg.speed_max <= 30.0, "must be <= 30 m/s"),
        ("turn_prob", 0.0 <= cfg.turn_prob <= 1.0, "must be in [0, 1]"),
        ("stop_prob", 0.0 <= cfg.stop_prob <= 1.0, "must be in [0, 1]"),
        ("noise_std", cfg.noise_std >= 0.0, "must be >= 0"),
        ("train_split", cfg.train_split != cfg.val_split, "must differ from val_split"),
    ]
    for name, ok, why in rules:
        if not ok:
            raise StageError(f"[synth] {name} = {getattr(cfg, name)!r}: {why}")
    check_official_version(cfg)


def check_official_version(cfg: SynthConfig) -> None:
    """Under an official version the splits are the official ones: the split names must be that version's and the
    scene counts fit its lists (one line naming the key otherwise)."""
    official = VERSION_SPLITS.get(cfg.version, ())
    if len(official) != 2:
        return
    lists = official_splits()
    for key, want, count in (("train_split", official[0], cfg.scenes - cfg.val_scenes),
                             ("val_split", official[1], cfg.val_scenes)):
        if getattr(cfg, key) != want:
            raise StageError(f"[synth] {key} = {getattr(cfg, key)!r}: version {cfg.version} has the official splits "
                             f"{official[0]} / {official[1]}; set {key} = {want!r}")
        if count > len(lists[want]):
            raise StageError(f"[synth] scenes = {cfg.scenes}, val_scenes = {cfg.val_scenes}: {want} of "
                             f"{cfg.version} has {len(lists[want])} scenes, this world would put {count} there")


# ----------------------------------------------------------------------------- static tables
def vocabulary(seed: int) -> dict[str, list[dict]]:
    """category, attribute, visibility and sensor tables (the official vocabulary)."""
    return {
        "category": [{"token": token(seed, "category", n), "name": n, "description": d} for n, d in CATEGORIES.items()],
        "attribute": [{"token": token(seed, "attribute", n), "name": n, "description": d} for n,
                      d in ATTRIBUTES.items()],
        "visibility": [{"token": k, "level": v, "description": _VISIBILITY_DESC[k]} for k, v in VISIBILITY.items()],
        "sensor": [{"token": token(seed, "sensor", c), "channel": c, "modality": "camera"} for c in CAMERAS]
        + [{"token": token(seed, "sensor", LIDAR), "channel": LIDAR, "modality": "lidar"}],
    }


def attribute_name(thing: Thing, speed: float) -> str:
    """The nuScenes attribute consistent with a thing's motion and role ('' for none)."""
    moving = speed > MOVING_SPEED
    if thing.category in _VEHICLES:
        if moving:
            return "vehicle.moving"
        return "vehicle.stopped" if thing.role in ("moving", "stopped") else "vehicle.parked"
    if thing.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if thing.rider else "cycle.without_rider"
    if thing.category.startswith("human.pedestrian"):
        if moving:
            return "pedestrian.moving"
        return "pedestrian.sitting_lying_down" if thing.role == "sitting" else "pedestrian.standing"
    return ""


def visibility_token(visible: int, seen: int) -> str:
    """'1'..'4' from the fraction of the object's unoccluded camera pixels that are visible."""
    frac = visible / seen if seen > 0 else 0.0
    return "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"


# ----------------------------------------------------------------------------- one scene
@dataclass
class SceneWriter:
    """Accumulates one scene's records while its keyframes are rendered."""

    out: Path
    cfg: SynthConfig
    world: World
    rig: Rig
    tables: dict[str, list[dict]]
    log: str = ""
    samples: list[dict] = field(default_factory=list)
    chains: dict[str, list[dict]] = field(default_factory=dict)      # channel -> sample_data in time order
    tracks: dict[int, list[dict]] = field(default_factory=dict)      # thing index -> its annotations
    calib: dict[str, dict] = field(default_factory=dict)             # channel -> calibrated_sensor record
    stats: dict[str, int] = field(default_factory=lambda: {"images": 0, "lidar_points": 0, "bytes": 0})

    @property
    def seed(self) -> int:
        return self.cfg.seed

    @property
    def scene(self) -> int:
        return self.world.index

    def start(self) -> None:
        """log, map (+ PNG) and calibrated_sensor records."""
        s, seed = self.scene, self.seed
        self.log = f"synth{seed}-2018-08-01-{s:04d}"
        log_token = token(seed, "log", s)
        self.tables["log"].append({"token": log_token, "logfile": self.log, "vehicle": "synth",
                                   "date_captured": "2018-08-01", "location": "synth-town"})
        map_token = token(seed, "map", s)
        filename = f"maps/{map_token}.png"
        self._write(filename, ground.map_mask_png(self.world.classes))
        self.tables["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                                   "filename": filename})
        for cam in self.rig.cameras:
            self._calibration(cam.name, cam.translation, cam.rotation, cam.intrinsic.tolist())
        self._calibration(LIDAR, self.rig.lidar_translation, self.rig.lidar_rotation, [])

    def _calibration(self, channel: str, translation: list, rotation: list, intrinsic: list) -> None:
        rec = {"token": token(self.seed, "calibrated_sensor", self.scene, channel),
               "sensor_token": token(self.seed, "sensor", channel), "translation": list(translation),
               "rotation": list(rotation), "camera_intrinsic": intrinsic}
        self.calib[channel] = rec
        self.tables["calibrated_sensor"].append(rec)

    def _write(self, rel: str, data: bytes) -> None:
        path = self.out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        self.stats["bytes"] += len(data)

    def _sample_data(self, channel: str, timestamp: int, sample: str, *, key: bool, filename: str,
                     fileformat: str, width: int, height: int) -> tuple[dict, dict]:
        """A sample_data record and its own ego_pose record at ``timestamp``."""
        sd_token = token(self.seed, "sample_data", self.scene, channel, timestamp)
        xy, yaw = self.world.ego_pose(np.array([scene_time(self.scene, timestamp)]))
        pose = {"token": token(self.seed, "ego_pose", self.scene, channel, timestamp), "timestamp": timestamp,
                "rotation": yaw_to_quat(yaw[0]).tolist(), "translation": [float(xy[0, 0]), float(xy[0, 1]), 0.0]}
        self.tables["ego_pose"].append(pose)
        rec = {"token": sd_token, "sample_token": sample, "ego_pose_token": pose["token"],
               "calibrated_sensor_token": token(self.seed, "calibrated_sensor", self.scene, channel),
               "timestamp": timestamp, "fileformat": fileformat, "is_key_frame": key, "height": height,
               "width": width, "filename": filename, "prev": "", "next": ""}
        self.chains.setdefault(channel, []).append(rec)
        self.tables["sample_data"].append(rec)
        return rec, pose

    def keyframe(self, frame: int, run: StageRun) -> None:
        """Render and record keyframe ``frame``: LIDAR_TOP, six cameras, annotations, then the sweeps after it."""
        ts = sensor_timestamps(self.scene, frame, 0.0, 0)[0]
        sample = token(self.seed, "sample", self.scene, frame)
        self.samples.append({"token": sample, "timestamp": ts, "prev": "", "next": "",
                             "scene_token": token(self.seed, "scene", self.scene)})
        with run.phase("lidar"):
            points = render_lidar(self.world, self.rig.lidar2ego, scene_time(self.scene, ts),
                                  self.cfg.lidar_azimuths, self.cfg.lidar_beams)
            name = f"samples/{LIDAR}/{self.log}__{LIDAR}__{ts}.pcd.bin"
            self._write(name, points.tobytes())
            _, lidar_pose = self._sample_data(LIDAR, ts, sample, key=True, filename=name, fileformat="pcd", width=0,
                                                height=0)
            self.stats["lidar_points"] += len(points)
        seen = np.zeros(len(self.world.things), dtype=np.int64)
        visible = np.zeros_like(seen)
        for cam in self.rig.cameras:
            cam_ts = sensor_timestamps(self.scene, frame, cam.time_offset, 0)[0]
            out = self._camera(cam, cam_ts, sample, True, run)
            seen += out["seen"]
            visible += out["visible"]
        with run.phase("annotations"):
            self._annotate(frame, sample, scene_time(self.scene, ts), points, lidar_pose, seen, visible)
        if self.cfg.sweeps and frame < self.cfg.keyframes - 1:
            for cam in self.rig.cameras:
                for sweep_ts in sensor_timestamps(self.scene, frame, cam.time_offset, self.cfg.sweeps)[1:]:
                    nearest = frame if sweep_ts - ts < 250_000 else frame + 1
                    self._camera(cam, sweep_ts, token(self.seed, "sample", self.scene, nearest), False, run)

    def _camera(self, cam, timestamp: int, sample: str, key: bool, run: StageRun) -> dict:
        with run.phase("cameras" if key else "sweeps"):
            out = render_camera(self.world, cam, scene_time(self.scene, timestamp))
        with run.phase("jpeg"):
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out["image"], cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            assert ok
            name = f"{'samples' if key else 'sweeps'}/{cam.name}/{self.log}__{cam.name}__{timestamp}.jpg"
            self._write(name, buf.tobytes())
            self._sample_data(cam.name, timestamp, sample, key=key, filename=name, fileformat="jpg", width=cam.width,
                              height=cam.height)
            self.stats["images"] += 1
        return out

    def _annotate(self, frame: int, sample: str, t: float, points: np.ndarray, lidar_pose: dict,
                  seen: np.ndarray, visible: np.ndarray) -> None:
        """sample_annotation records (global boxes at the sample time) of the things near the ego."""
        world = self.world
        centres, yaws = world.poses(t)
        ego_xy, _ = world.ego_pose(np.array([t]))
        near = np.linalg.norm(centres[:, :2] - ego_xy[0], axis=1) <= ANNOTATION_RANGE
        idx = np.nonzero(world.scenery.annotated & near)[0]
        if len(idx) == 0:
            return
        boxes = [(centres[i].tolist(), world.scenery.size[i].tolist(), yaw_to_quat(yaws[i]).tolist()) for i in idx]
        counts = lidar_counts(points, self.calib[LIDAR], lidar_pose, boxes)
        ahead, behind = world.poses(t + 0.05)[0], world.poses(t - 0.05)[0]
        for j, i in enumerate(idx):
            thing = world.things[i]
            speed = float(np.linalg.norm(ahead[i, :2] - behind[i, :2]) / 0.1)
            attr = attribute_name(thing, speed)
            translation, size, rotation = boxes[j]
            self.tracks.setdefault(int(i), []).append({
                "token": token(self.seed, "sample_annotation", self.scene, int(i), frame), "sample_token": sample,
                "instance_token": token(self.seed, "instance", self.scene, int(i)),
                "visibility_token": visibility_token(int(visible[i]), int(seen[i])),
                "attribute_tokens": [token(self.seed, "attribute", attr)] if attr else [],
                "translation": translation, "size": size, "rotation": rotation, "prev": "", "next": "",
                "num_lidar_pts": int(counts[j]), "num_radar_pts": 0})

    def finish(self) -> None:
        """Link prev/next chains (samples, sample_data per channel, annotations per instance); scene, instances."""
        _link(self.samples)
        self.tables["sample"] += self.samples
        for chain in self.chains.values():
            _link(chain)
        cat_tokens = {n: token(self.seed, "category", n) for n in CATEGORIES}
        keep_single = self.cfg.keyframes == 1
        for i, anns in sorted(self.tracks.items()):
            if len(anns) < 2 and not keep_single:
                continue                 # seen at one keyframe only (at the edge of the range): no velocity
            _link(anns)
            self.tables["sample_annotation"] += anns
            self.tables["instance"].append({
                "token": anns[0]["instance_token"], "category_token": cat_tokens[self.world.things[i].category],
                "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                "last_annotation_token": anns[-1]["token"]})
        self.tables["scene"].append({
            "token": token(self.seed, "scene", self.scene), "log_token": token(self.seed, "log", self.scene),
            "nbr_samples": len(self.samples), "first_sample_token": self.samples[0]["token"],
            "last_sample_token": self.samples[-1]["token"], "name": scene_names(self.cfg)[self.scene],
            "description": self.world.description})


def official_names(cfg: SynthConfig) -> tuple[tuple[str, ...], tuple[str, ...]] | None:
    """For a world written under an official version with a train and a val split (``v1.0-mini``,
    ``v1.0-trainval``): the first official scene names of each (train, val); None for any other version."""
    official = VERSION_SPLITS.get(cfg.version, ())
    if len(official) != 2:
        return None
    lists = official_splits()
    return lists[official[0]][:cfg.scenes - cfg.val_scenes], lists[official[1]][:cfg.val_scenes]


def scene_names(cfg: SynthConfig) -> list[str]:
    """The scenes' names: ``scene-0000``, ... ; under an official version (:func:`official_names`) that version's
    own scene names, training scenes first, so the official split lists apply without a splits.json."""
    names = official_names(cfg)
    return [f"scene-{s:04d}" for s in range(cfg.scenes)] if names is None else [*names[0], *names[1]]


def _link(records: list[dict]) -> None:
    """Set prev/next tokens along a time-ordered list."""
    for a, b in zip(records[:-1], records[1:]):
        a["next"], b["prev"] = b["token"], a["token"]


def lidar_counts(points: np.ndarray, calib: dict, pose: dict, boxes: list[tuple]) -> np.ndarray:
    """LIDAR_TOP points (sensor frame ``[N, >=3]``) inside each global box (translation, size, rotation).

    Exactly ``geometry.points_in_boxes`` on the points taken to the global frame through the records;
    each box only looks at the points within its bounding circle.
    """
    p = np.asarray(points[:, :3], dtype=np.float64)
    p = apply_transform(make_transform(np.array(calib["translation"]), np.array(calib["rotation"])), p)
    p = apply_transform(make_transform(np.array(pose["translation"]), np.array(pose["rotation"])), p)
    counts = np.zeros(len(boxes), dtype=np.int64)
    for j, (centre, size, rotation) in enumerate(boxes):
        radius = 0.5 * float(np.linalg.norm(size)) + 0.5
        near = np.nonzero(np.sum((p - np.array(centre)) ** 2, axis=1) <= radius * radius)[0]
        if len(near):
            yaw = quat_to_yaw(np.array([rotation]))
            counts[j] = int(points_in_boxes(p[near], np.array([centre]), np.array([size]), yaw).sum())
    return counts


# ----------------------------------------------------------------------------- the stage
def splits(cfg: SynthConfig) -> dict[str, list[str]]:
    """splits.json: the last ``cfg.val_scenes`` scenes are the val split, the others train."""
    names = scene_names(cfg)
    n_train = cfg.scenes - cfg.val_scenes
    return {cfg.train_split: names[:n_train], cfg.val_split: names[n_train:]}


def estimate_bytes(cfg: SynthConfig) -> int:
    """Rough size of the dataset (JPEGs ~0.3 byte/pixel at quality 90, 20 bytes per LiDAR point)."""
    rig = load_rig(cfg.image_scale)
    pixels = rig.cameras[0].width * rig.cameras[0].height
    keyframes = cfg.scenes * cfg.keyframes
    images = keyframes * 6 * (1 + cfg.sweeps)
    return int(images * pixels * 0.3 + keyframes * cfg.lidar_azimuths * cfg.lidar_beams * 20 * 0.95)


def render_scene(out_dir: Path, cfg: SynthConfig, scene: int) -> tuple[dict[str, list[dict]], dict, dict]:
    """Render scene ``scene`` and write its files under ``out_dir``: its table records (in the order a sequential
    run appends them), its stats and the seconds of each phase."""
    run = StageRun("synth", quiet=True)
    tables: dict[str, list[dict]] = {name: [] for name in TABLES}
    with run.phase("world"):
        writer = SceneWriter(out_dir, cfg, build_world(cfg, scene), load_rig(cfg.image_scale), tables)
        writer.start()
        writer.world.ground_colour()
    for frame in range(cfg.keyframes):
        writer.keyframe(frame, run)
    writer.finish()
    return tables, writer.stats, run.phases


def _single_threaded() -> None:
    """A rendering worker's set-up: one OpenCV thread (the workers are the parallelism)."""
    cv2.setNumThreads(1)


def scene_results(out_dir: Path, cfg: SynthConfig, workers: int) -> Iterator[tuple[dict, dict, dict]]:
    """:func:`render_scene` of every scene, in scene order, on ``workers`` processes (1: in this process)."""
    if workers <= 1 or cfg.scenes == 1:
        yield from (render_scene(out_dir, cfg, s) for s in range(cfg.scenes))
        return
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold torch / OpenCV thread pools
    with concurrent.futures.ProcessPoolExecutor(min(workers, cfg.scenes), mp_context=ctx,
                                                initializer=_single_threaded) as pool:
        yield from pool.map(render_scene, itertools.repeat(out_dir), itertools.repeat(cfg), range(cfg.scenes))


def generate(out_dir: Path, cfg: SynthConfig, run: StageRun, *, workers: int | None = None) -> dict:
    """Write the whole dataset into ``out_dir`` (an empty directory) with ``workers`` processes (default: one per
    core), scene by scene; the files are the same bytes for any number of workers. Returns stats for the summary."""
    check_config(cfg)
    out_dir = Path(out_dir)
    rig = load_rig(cfg.image_scale)
    workers = workers or os.cpu_count() or 1
    run.item_name = "keyframes"
    run.say(f"{cfg.scenes} scenes x {cfg.keyframes} keyframes, 6 cameras at {rig.cameras[0].width}x"
            f"{rig.cameras[0].height} + LIDAR_TOP, ~{estimate_bytes(cfg) / 1e6:.0f} MB, "
            f"{min(workers, cfg.scenes)} rendering processes")
    tables = {name: [] for name in TABLES}
    tables.update(vocabulary(cfg.seed))
    t0 = time.perf_counter()
    stats = {"images": 0, "lidar_points": 0, "bytes": 0}
    for scene_tables, scene_stats, phases in run.track(scene_results(out_dir, cfg, workers), cfg.scenes, "scenes"):
        for name, records in scene_tables.items():
            tables[name] += records
        for k in stats:
            stats[k] += scene_stats[k]
        for k, v in phases.items():
            run.phases[k] = run.phases.get(k, 0.0) + v
        run.items += cfg.keyframes
    with run.phase("tables"):
        stats["bytes"] += write_tables(out_dir, cfg, tables)
    elapsed = time.perf_counter() - t0
    run.bytes_written = stats["bytes"]
    keyframes = cfg.scenes * cfg.keyframes
    return {"scenes": cfg.scenes, "keyframes": keyframes, "images": stats["images"],
            "lidar_points": stats["lidar_points"], "annotations": len(tables["sample_annotation"]),
            "instances": len(tables["instance"]), "frames_per_s": round(keyframes / elapsed, 3),
            "seconds": round(elapsed, 3), "bytes": stats["bytes"], "workers": min(workers, cfg.scenes)}


def write_tables(out_dir: Path, cfg: SynthConfig, tables: dict[str, list[dict]]) -> int:
    """Write the 13 JSON tables and splits.json under ``out_dir / cfg.version``; returns bytes written."""
    root = out_dir / cfg.version
    root.mkdir(parents=True, exist_ok=True)
    total = 0
    for name in TABLES:
        blob = json.dumps(tables[name], indent=1).encode()
        (root / f"{name}.json").write_bytes(blob)
        total += len(blob)
    if official_names(cfg) is not None:  # as the real version: the official split lists, no splits.json
        return total
    blob = json.dumps(splits(cfg), indent=1).encode()
    (root / "splits.json").write_bytes(blob)
    return total + len(blob)
