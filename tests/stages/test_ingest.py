"""`sfcli ingest`: store layout, devkit agreement (GT, velocities, projections), validation of bad input."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion

from pipelines.core.config import Config, IngestConfig
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import scale_intrinsic, yaw_to_quat
from pipelines.core.stores import open_store, read_ragged, state
from pipelines.core.vocabulary import ATTRIBUTES, CAMERAS, CATEGORIES, LIDAR, VISIBILITY
from pipelines.data.rig import rig_path
from pipelines.stages.ingest import run_ingest

SCALE = 0.02                     # 32 x 18 images
HW = (18, 32)
T0 = 1_532_402_927_000_000       # us


# ----------------------------------------------------------------------------- a hand-written dataset
def _ego(t: float, scene: int) -> tuple[list[float], list[float]]:
    """Ego pose at ``t`` seconds into a scene: driving forward while turning gently."""
    yaw = 0.1 + 0.05 * t + scene
    return [100.0 * scene + 5.0 * t, 50.0 + 0.2 * t * t, 0.0], yaw_to_quat(yaw).tolist()


def _objects(scene: int) -> list[dict]:
    """Instances of a scene: category, attribute, frames present, position(t), yaw, size."""
    return [
        dict(cat="vehicle.car", attr="vehicle.moving", frames=(0, 1, 2), pos=lambda t: (12 + 3 * t, 52, 0.8),
             yaw=0.3, size=[1.9, 4.5, 1.6]),
        dict(cat="human.pedestrian.adult", attr="pedestrian.moving", frames=(0, 1), pos=lambda t: (6, 47 + t, 0.9),
             yaw=1.5, size=[0.6, 0.7, 1.8]),
        dict(cat="vehicle.bicycle", attr="cycle.with_rider", frames=(1, 2), pos=lambda t: (3 - 2 * t, 55, 0.7),
             yaw=3.0, size=[0.6, 1.7, 1.4]),
        dict(cat="movable_object.barrier", attr=None, frames=(2,), pos=lambda t: (9, 44, 0.5), yaw=0.0,
             size=[2.0, 0.5, 1.0]),
        dict(cat="static_object.bicycle_rack", attr=None, frames=(0, 1, 2), pos=lambda t: (4, 56, 0.5), yaw=0.1,
             size=[3.0, 1.0, 1.0]),
        dict(cat="human.pedestrian.wheelchair", attr=None, frames=(0,), pos=lambda t: (8, 49, 0.7), yaw=0.2,
             size=[0.8, 1.0, 1.3]),
    ]


def _lidar_points(rng: np.random.Generator) -> np.ndarray:
    """A ring of LiDAR returns 8 m around the sensor ``[720, 5]`` float32 (x, y, z, intensity, ring)."""
    az = np.repeat(np.linspace(-np.pi, np.pi, 180, endpoint=False), 4)
    z = np.tile([-1.5, -0.5, 0.5, 1.0], 180)
    r = 8.0 + rng.uniform(0, 2, len(az))
    return np.stack([r * np.cos(az), r * np.sin(az), z, rng.uniform(0, 100, len(az)), np.tile(np.arange(4), 180)],
                    -1).astype(np.float32)


def _chain(records: list[dict]) -> list[dict]:
    for a, b in zip(records[:-1], records[1:]):
        a["next"], b["prev"] = b["token"], a["token"]
    return records


def write_dataset(root: Path, version: str = "v1.0-mini", names: tuple[str, ...] = ("scene-0061", "scene-0103"),
                  annotated: bool = True, sweeps: bool = True) -> Path:
    """A small valid nuScenes-format dataroot: 3 key frames per scene, 6 cameras + LIDAR_TOP, one camera sweep
    between key frames, annotations (moving, lone, gapped, racks, non-detection), tiny JPEGs and .pcd.bin files.
    The second scene's last key frame comes 2 s after the one before (a velocity gap)."""
    rig = json.loads(Path(rig_path()).read_text())
    rng = np.random.default_rng(0)
    t = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                               "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    t["category"] = [dict(token=f"cat-{i}", name=n, description=d) for i, (n, d) in enumerate(CATEGORIES.items())]
    t["attribute"] = [dict(token=f"attr-{i}", name=n, description=d) for i, (n, d) in enumerate(ATTRIBUTES.items())]
    t["visibility"] = [dict(token=k, level=v, description="") for k, v in VISIBILITY.items()]
    t["log"] = [dict(token="log-0", logfile="synthetic", vehicle="n015", date_captured="2018-07-24",
                     location="singapore-onenorth")]
    t["map"] = [dict(token="map-0", log_tokens=["log-0"], category="semantic_prior", filename="maps/map.png")]
    for c in CAMERAS + (LIDAR,):
        cal = rig["cameras"].get(c) or rig["lidar"][c]
        t["sensor"].append(dict(token=f"sensor-{c}", channel=c, modality="lidar" if c == LIDAR else "camera"))
        k = scale_intrinsic(np.array(cal["camera_intrinsic"]), SCALE, SCALE).tolist() if c != LIDAR else []
        t["calibrated_sensor"].append(dict(token=f"cs-{c}", sensor_token=f"sensor-{c}",
                                           translation=cal["translation"], rotation=cal["rotation"],
                                           camera_intrinsic=k))
    category_token = {r["name"]: r["token"] for r in t["category"]}
    attribute_token = {r["name"]: r["token"] for r in t["attribute"]}
    image = cv2.imencode(".jpg", rng.integers(0, 255, HW + (3,), dtype=np.uint8))[1].tobytes()
    for s, name in enumerate(names):
        times = [0.0, 0.5, 1.0] if s == 0 else [0.0, 0.5, 2.5]
        samples = _chain([dict(token=f"sample-{s}-{f}", timestamp=T0 + s * 100_000_000 + int(tt * 1e6), prev="",
                               next="", scene_token=f"scene-{s}") for f, tt in enumerate(times)])
        t["sample"] += samples
        t["scene"].append(dict(token=f"scene-{s}", log_token="log-0", nbr_samples=3, name=name, description="",
                               first_sample_token=samples[0]["token"], last_sample_token=samples[-1]["token"]))
        for c_i, c in enumerate(CAMERAS + (LIDAR,)):
            chain = []
            for f, sample in enumerate(samples):
                stamps = ([(sample["timestamp"] - 250_000, False)] if sweeps and f and c != LIDAR else [])
                stamps.append((sample["timestamp"] + (0 if c == LIDAR else (c_i - 2) * 8_000), True))
                for k, (stamp, key) in enumerate(stamps):
                    tok = f"sd-{s}-{f}-{c}-{k}"
                    ext = "pcd.bin" if c == LIDAR else "jpg"
                    fname = f"{'samples' if key else 'sweeps'}/{c}/{tok}.{ext}"
                    pose = _ego((stamp - T0 - s * 100_000_000) / 1e6, s)
                    t["ego_pose"].append(dict(token=f"ep-{tok}", timestamp=stamp, translation=pose[0],
                                              rotation=pose[1]))
                    chain.append(dict(token=tok, sample_token=sample["token"], ego_pose_token=f"ep-{tok}",
                                      calibrated_sensor_token=f"cs-{c}", timestamp=stamp,
                                      fileformat="pcd" if c == LIDAR else "jpg", is_key_frame=key,
                                      height=0 if c == LIDAR else HW[0], width=0 if c == LIDAR else HW[1],
                                      filename=fname, prev="", next=""))
                    path = root / fname
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_bytes(_lidar_points(rng).tobytes() if c == LIDAR else image)
            t["sample_data"] += _chain(chain)
        if not annotated:
            continue
        for o_i, obj in enumerate(_objects(s)):
            inst = f"inst-{s}-{o_i}"
            anns = _chain([dict(token=f"ann-{s}-{o_i}-{f}", sample_token=samples[f]["token"], instance_token=inst,
                                visibility_token=str(1 + (o_i + f) % 4),
                                attribute_tokens=[attribute_token[obj["attr"]]] if obj["attr"] else [],
                                translation=[p + 100.0 * s * (i == 0) for i, p in enumerate(obj["pos"](times[f]))],
                                size=obj["size"], rotation=yaw_to_quat(obj["yaw"] + 0.1 * f).tolist(),
                                prev="", next="", num_lidar_pts=3 * f + o_i, num_radar_pts=f)
                           for f in obj["frames"]])
            t["sample_annotation"] += anns
            t["instance"].append(dict(token=inst, category_token=category_token[obj["cat"]],
                                      nbr_annotations=len(anns), first_annotation_token=anns[0]["token"],
                                      last_annotation_token=anns[-1]["token"]))
    (root / "maps").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "map.png").write_bytes(cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes())
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, records in t.items():
        (root / version / f"{name}.json").write_text(json.dumps(records, indent=0))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("nusc") / "data")


@pytest.fixture(scope="module")
def ingested(dataset: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("out") / "ingest.zarr"
    report = ingest(dataset, out)
    return open_store(out), report


def ingest(root: Path, out: Path | str, version: str = "v1.0-mini", split: str | None = None,
           cfg: Config | None = None) -> dict:
    return run_ingest(root, version, split, str(out), cfg or Config(), StageRun("ingest", quiet=True))


def load_table(root: Path, name: str, version: str = "v1.0-mini") -> list[dict]:
    return json.loads((root / version / f"{name}.json").read_text())


def save_table(root: Path, name: str, records: object, version: str = "v1.0-mini") -> None:
    (root / version / f"{name}.json").write_text(json.dumps(records))


# ----------------------------------------------------------------------------- layout
def test_store_layout_and_order(ingested) -> None:
    g, report = ingested
    a = g.attrs
    assert a["stage"] == "ingest" and a["complete"] is True and a["fingerprint"]
    assert a["splits"] == ["mini_train", "mini_val"] and a["split_counts"] == {"mini_train": 3, "mini_val": 3}
    assert a["cameras"] == list(CAMERAS) and a["num_samples"] == 6 and a["version"] == "v1.0-mini"
    assert set(a["upstream"]["dataset"]) == {"dataroot", "version", "tables_sha256"}
    s = g["samples"]
    shapes = {"token": (6,), "lidar_ego2global": (6, 4, 4), "cam_intrinsic": (6, 6, 3, 3), "cam2bev": (6, 6, 4, 4),
              "image_path": (6, 6), "image_hw": (6, 6, 2), "cam_timestamp": (6, 6), "split": (6,)}
    for name, shape in shapes.items():
        assert s[name].shape == shape and s[name].chunks[0] == 1, name
    assert s["prev"].dtype == np.int64 and s["split"].dtype == np.int8 and s["image_hw"].dtype == np.int32
    assert list(s["token"][:]) == [f"sample-{i}-{f}" for i in range(2) for f in range(3)]
    assert list(s["prev"][:]) == [-1, 0, 1, -1, 3, 4]
    assert list(s["scene_start"][:]) == [True, False, False, True, False, False]
    assert list(s["split"][:]) == [0, 0, 0, 1, 1, 1] and list(s["frame"][:]) == [0, 1, 2] * 2
    assert (s["image_hw"][:] == HW).all() and s["image_path"][0, 0] == "samples/CAM_FRONT/sd-0-0-CAM_FRONT-0.jpg"
    assert s["lidar_timestamp"][4] == s["timestamp"][4] and s["cam_timestamp"][4, 0] == s["timestamp"][4] - 16_000
    assert "sweep_path" not in s
    assert report["num_samples"] == 6 and report["num_boxes"] == 16 and report["num_racks"] == 6


def assert_gt_matches_devkit(root: Path, version: str, g) -> int:
    """Per-sample GT of the store equals the devkit's load_gt_of_sample_tokens; returns the NaN velocities seen."""
    from nuscenes import NuScenes
    from nuscenes.eval.common.loaders import load_gt_of_sample_tokens
    from nuscenes.eval.detection.data_classes import DetectionBox

    nusc = NuScenes(version, str(root), verbose=False)
    tokens = list(g["samples/token"][:])
    gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox)
    classes, attributes, b = g.attrs["classes"], g.attrs["attributes"], g["boxes"]
    nan_seen = 0
    for row, tok in enumerate(tokens):
        ref = gt[tok]
        got = {k: read_ragged(b, k, row) for k in ("center_global", "size", "rotation_global", "velocity_global",
                                                   "label", "attribute", "num_pts", "center", "velocity")}
        assert len(ref) == len(got["label"])
        if not ref:
            continue
        np.testing.assert_allclose(got["center_global"], [bx.translation for bx in ref])
        np.testing.assert_allclose(got["size"], [bx.size for bx in ref])
        np.testing.assert_allclose(got["rotation_global"], [bx.rotation for bx in ref])
        ref_vel = np.array([bx.velocity for bx in ref], dtype=np.float64)
        np.testing.assert_allclose(got["velocity_global"], ref_vel, rtol=1e-12, atol=1e-12)  # NaN where NaN
        assert (np.isnan(got["velocity"]) == np.isnan(ref_vel)).all()
        nan_seen += int(np.isnan(ref_vel).any(1).sum())
        assert [classes[i] for i in got["label"]] == [bx.detection_name for bx in ref]
        assert got["num_pts"].tolist() == [bx.num_pts for bx in ref]
        assert [attributes[i] if i >= 0 else "" for i in got["attribute"]] == [bx.attribute_name for bx in ref]
        lidar = nusc.get("sample_data", nusc.get("sample", tok)["data"]["LIDAR_TOP"])
        ego = nusc.get("ego_pose", lidar["ego_pose_token"])
        q = Quaternion(ego["rotation"])
        expect = [q.inverse.rotate(np.array(bx.translation) - ego["translation"]) for bx in ref]
        np.testing.assert_allclose(got["center"], expect, atol=1e-9)
        v_expect = [q.inverse.rotate(np.array([*bx.velocity, 0.0]))[:2] for bx in ref]
        np.testing.assert_allclose(got["velocity"], v_expect, atol=1e-9)
    return nan_seen


def test_gt_matches_devkit(dataset: Path, ingested) -> None:
    assert assert_gt_matches_devkit(dataset, "v1.0-mini", ingested[0]) == 5  # 2 lone barriers, 3 over the 2-s gap


def test_racks_and_yaw(ingested) -> None:
    g, _ = ingested
    center, yaw = read_ragged(g["racks"], "center_global", 1), read_ragged(g["racks"], "yaw", 1)
    assert center.shape == (1, 3) and np.allclose(center[0], [4, 56, 0.5])
    ego_yaw = 0.1 + 0.05 * 0.5  # _ego at t = 0.5 s of scene 0
    assert np.isclose(yaw[0], 0.1 + 0.1 - ego_yaw)
    car_yaw = read_ragged(g["boxes"], "yaw", 2)[0]
    assert np.isclose(car_yaw, 0.3 + 0.2 - (0.1 + 0.05))


def test_cam2bev_hand_computed(dataset: Path, ingested) -> None:
    g, _ = ingested
    sd = {r["token"]: r for r in load_table(dataset, "sample_data")}
    ep = {r["token"]: r for r in load_table(dataset, "ego_pose")}
    cs = {r["token"]: r for r in load_table(dataset, "calibrated_sensor")}
    lidar, cam = sd["sd-1-1-LIDAR_TOP-0"], sd["sd-1-1-CAM_FRONT_LEFT-1"]
    p_cam = np.array([0.3, -0.2, 5.0])
    c, e = cs[cam["calibrated_sensor_token"]], ep[cam["ego_pose_token"]]
    p_ego = Quaternion(c["rotation"]).rotate(p_cam) + c["translation"]
    p_global = Quaternion(e["rotation"]).rotate(p_ego) + e["translation"]
    el = ep[lidar["ego_pose_token"]]
    p_bev = Quaternion(el["rotation"]).inverse.rotate(p_global - np.array(el["translation"]))
    m = g["samples/cam2bev"][4, CAMERAS.index("CAM_FRONT_LEFT")]
    np.testing.assert_allclose(m[:3, :3] @ p_cam + m[:3, 3], p_bev, atol=1e-9)


def test_depth_matches_devkit_projection(dataset: Path, ingested) -> None:
    from nuscenes import NuScenes
    from nuscenes.nuscenes import NuScenesExplorer

    g, _ = ingested
    nusc = NuScenes("v1.0-mini", str(dataset), verbose=False)
    explorer = NuScenesExplorer(nusc)
    off = np.asarray(g["depth/uvd/offsets"][:])
    assert len(off) == 6 * 6 + 1
    total = 0
    for row in (0, 4):
        sample = nusc.get("sample", str(g["samples/token"][row]))
        for c, cam in enumerate(CAMERAS):
            pts, depth, _ = explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"][cam],
                                                             min_dist=0.5)
            ref = np.concatenate([pts[:2].T, depth[:, None]], 1)
            ours = read_ragged(g["depth"], "uvd", row * 6 + c, off)
            assert ((ours[:, 2] >= 0.5) & (ours[:, 2] <= 80)).all()
            assert (ours[:, :2] >= -0.5).all() and (ours[:, 0] < HW[1] - 0.5).all() and (ours[:, 1] < HW[0] - 0.5).all()
            inner = ours[(ours[:, 0] > 1) & (ours[:, 0] < HW[1] - 1) & (ours[:, 1] > 1) & (ours[:, 1] < HW[0] - 1)]
            assert len(inner) == len(ref)
            np.testing.assert_allclose(inner[np.lexsort(inner.T)], ref[np.lexsort(ref.T)], atol=2e-3)
            total += len(ref)
    assert total > 50


def test_sweeps(dataset: Path, tmp_path: Path) -> None:
    cfg = dataclasses.replace(Config(), ingest=IngestConfig(cam_sweeps=2))
    ingest(dataset, tmp_path / "s.zarr", cfg=cfg)
    s = open_store(tmp_path / "s.zarr")["samples"]
    path, m, stamp = s["sweep_path"][:], s["sweep_cam2bev"][:], s["sweep_timestamp"][:]
    assert path.shape == (6, 6, 2) and m.shape == (6, 6, 2, 4, 4)
    assert (path[[0, 3]] == "").all() and (path[:, :, 1] == "").all() and np.isnan(m[0]).all()
    assert path[1, 2, 0] == "sweeps/CAM_FRONT_LEFT/sd-0-1-CAM_FRONT_LEFT-0.jpg"
    assert stamp[1, 2, 0] == s["timestamp"][1] - 250_000 and stamp[1, 2, 1] == -1
    # The sweep camera sits where the ego was 0.25 s earlier: its cam2bev differs from the key frame's by that.
    move = m[1, 0, 0, :3, 3] - s["cam2bev"][1, 0, :3, 3]
    assert 0.8 < np.linalg.norm(move) < 1.6


def test_split_restriction_and_unknown_split(dataset: Path, tmp_path: Path) -> None:
    ingest(dataset, tmp_path / "v.zarr", split="mini_val")
    g = open_store(tmp_path / "v.zarr")
    assert g.attrs["split_counts"] == {"mini_train": 0, "mini_val": 3} and g.attrs["split_selected"] == "mini_val"
    assert list(g["samples/scene_name"][:]) == ["scene-0103"] * 3 and list(g["samples/split"][:]) == [1] * 3
    assert list(g["samples/prev"][:]) == [-1, 0, 1] and list(g["samples/scene"][:]) == [1] * 3
    assert len(read_ragged(g["boxes"], "label", 0)) == 2  # car, pedestrian (not the rack, wheelchair)
    with pytest.raises(StageError, match=r"--split 'train'.*available: mini_train, mini_val"):
        ingest(dataset, tmp_path / "x.zarr", split="train")


def test_custom_splits_json(dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "d"
    shutil.copytree(dataset, root)
    (root / "v1.0-mini" / "splits.json").write_text(json.dumps({"a": ["scene-0103"], "b": ["scene-0061", "x"]}))
    ingest(root, tmp_path / "c.zarr", split="b")
    g = open_store(tmp_path / "c.zarr")
    assert g.attrs["splits"] == ["a", "b"] and g.attrs["split_counts"] == {"a": 0, "b": 3}
    (root / "v1.0-mini" / "splits.json").write_text(json.dumps({"a": ["scene-0103"], "c": ["x"]}))
    with pytest.raises(StageError, match=r"scene.json: split 'c'.*names none of its scenes"):
        ingest(root, tmp_path / "e.zarr", split="c")


def test_test_version_without_annotations(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "t", version="v1.0-test", names=("scene-0077", "scene-0078"), annotated=False)
    report = ingest(root, tmp_path / "t.zarr", version="v1.0-test")
    g = open_store(tmp_path / "t.zarr")
    assert g.attrs["splits"] == ["test"] and g.attrs["split_counts"] == {"test": 6}
    assert report["num_boxes"] == 0 and g["boxes/label/offsets"].shape == (7,) and g["boxes/label/values"].shape == (0,)
    assert g["racks/center/values"].shape == (0, 3) and g["depth/uvd/values"].shape[0] > 0


def test_output_url_and_never_complete_early(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ingest(dataset, "memory://ingest-test.zarr")
    assert state("memory://ingest-test.zarr") is True
    import pipelines.stages.ingest as mod

    def broken(*args: object) -> int:
        raise RuntimeError("interrupted")
    monkeypatch.setattr(mod, "write_depth", broken)
    with pytest.raises(RuntimeError):
        ingest(dataset, tmp_path / "i.zarr")
    assert state(tmp_path / "i.zarr") is False


def test_ragged_appender_flushes_whole_chunks(tmp_path: Path) -> None:
    from pipelines.core.stores import create_store
    from pipelines.stages.ingest import RaggedAppender

    g = create_store(tmp_path / "r.zarr", "test", {}, {})
    pieces = [np.full((n, 3), i, np.float32) for i, n in enumerate([3, 0, 5, 9, 2])]
    writer = RaggedAppender(g, "x", len(pieces), (3,), np.float32, chunk=4)
    for p in pieces:
        writer.add(p)
    assert writer.close() == 19 and g["x/values"].chunks == (4, 3)
    for i, p in enumerate(pieces):
        np.testing.assert_array_equal(read_ragged(g, "x", i), p)


# ----------------------------------------------------------------------------- bad input
def _edit(table: str, token: str, change: dict):
    def mutate(root: Path) -> None:
        records = load_table(root, table)
        record = next(r for r in records if r["token"] == token)
        record.update(change)
        save_table(root, table, records)
    return mutate


def _drop_field(table: str, token: str, field: str):
    def mutate(root: Path) -> None:
        records = load_table(root, table)
        next(r for r in records if r["token"] == token).pop(field)
        save_table(root, table, records)
    return mutate


def _file(rel: str, action: str):
    def mutate(root: Path) -> None:
        path = root / rel
        data = path.read_bytes()
        {"delete": path.unlink, "truncate": lambda: path.write_bytes(data[:-10]),
         "extend": lambda: path.write_bytes(data + b"abc"), "empty": lambda: path.write_bytes(b"")}[action]()
    return mutate


def _add_empty_scene(root: Path) -> None:
    """A scene record with no samples at all."""
    records = load_table(root, "scene")
    records.append({**records[0], "token": "scene-empty", "name": "scene-empty", "nbr_samples": 0,
                    "first_sample_token": "", "last_sample_token": ""})
    save_table(root, "scene", records)


def _delete_table(name: str):
    return lambda root: (root / "v1.0-mini" / f"{name}.json").unlink()


def _garble(name: str):
    return lambda root: (root / "v1.0-mini" / f"{name}.json").write_text('[{"token": "a",')


CAM = "samples/CAM_BACK/sd-0-1-CAM_BACK-1.jpg"
LID = "samples/LIDAR_TOP/sd-1-2-LIDAR_TOP-0.pcd.bin"
BAD_CASES = {
    "missing table": (_delete_table("visibility"), "visibility.json", "missing"),
    "malformed json": (_garble("sample"), "sample.json", "malformed JSON"),
    "sample.scene_token": (_edit("sample", "sample-0-1", {"scene_token": "nope"}), "sample.json", "'scene_token'"),
    "sd.ego_pose_token": (_edit("sample_data", "sd-0-0-CAM_FRONT-0", {"ego_pose_token": "nope"}),
                          "sample_data.json", "'ego_pose_token'"),
    "sd.calibrated_sensor_token": (_edit("sample_data", "sd-1-0-CAM_BACK-0", {"calibrated_sensor_token": "x"}),
                                   "sample_data.json", "'calibrated_sensor_token'"),
    "ann.instance_token": (_edit("sample_annotation", "ann-0-0-1", {"instance_token": "x"}),
                           "sample_annotation.json", "'instance_token'"),
    "ann.sample_token": (_edit("sample_annotation", "ann-0-1-0", {"sample_token": "x"}),
                         "sample_annotation.json", "'sample_token'"),
    "instance.category_token": (_edit("instance", "inst-1-2", {"category_token": "x"}), "instance.json",
                                "'category_token'"),
    "ann.attribute_tokens": (_edit("sample_annotation", "ann-0-0-1", {"attribute_tokens": ["x"]}),
                             "sample_annotation.json", "'attribute_tokens'"),
    "quaternion of 3": (_edit("ego_pose", "ep-sd-0-1-LIDAR_TOP-0", {"rotation": [1.0, 0.0, 0.0]}),
                        "ego_pose.json", "'rotation'"),
    "matrix as quaternion": (_edit("calibrated_sensor", "cs-CAM_FRONT", {"rotation": np.eye(3).tolist()}),
                             "calibrated_sensor.json", "3x3 matrix"),
    "non-unit quaternion": (_edit("sample_annotation", "ann-1-0-2", {"rotation": [2.0, 0.0, 0.0, 0.0]}),
                            "sample_annotation.json", "norm"),
    "string in quaternion": (_edit("ego_pose", "ep-sd-0-1-LIDAR_TOP-0", {"rotation": ["1", 0, 0, 0]}),
                             "ego_pose.json", "'rotation'"),
    "float timestamp": (_edit("sample_data", "sd-0-2-CAM_FRONT-1", {"timestamp": 1.5324e15}),
                        "sample_data.json", "'timestamp'"),
    "float sample timestamp": (_edit("sample", "sample-1-0", {"timestamp": float(T0)}), "sample.json",
                               "integer microseconds"),
    "nan translation": (_edit("ego_pose", "ep-sd-1-1-CAM_FRONT-1", {"translation": [float("nan"), 0.0, 0.0]}),
                        "ego_pose.json", "NaN"),
    "inf translation": (_edit("calibrated_sensor", "cs-LIDAR_TOP", {"translation": [0.0, float("inf"), 1.0]}),
                        "calibrated_sensor.json", "'translation'"),
    "nan box size": (_edit("sample_annotation", "ann-0-3-2", {"size": [1.0, float("nan"), 1.0]}),
                     "sample_annotation.json", "'size'"),
    "missing field": (_drop_field("sample_annotation", "ann-1-1-0", "translation"), "sample_annotation.json",
                      "'translation'"),
    "missing image": (_file(CAM, "delete"), CAM, "'filename'"),
    "truncated image": (_file(CAM, "truncate"), CAM, "JPEG"),
    "empty image": (_file(CAM, "empty"), CAM, "JPEG"),
    "image size": (_edit("sample_data", "sd-0-1-CAM_BACK-1", {"height": 900}), CAM, "'height/width'"),
    "missing sweep": (_file("sweeps/CAM_FRONT/sd-0-1-CAM_FRONT-0.jpg", "delete"), "sd-0-1-CAM_FRONT-0.jpg",
                      "'filename'"),
    "corrupt point cloud": (_file(LID, "extend"), LID, "multiple of 20"),
    "missing point cloud": (_file(LID, "delete"), LID, "'filename'"),
    "filename outside": (_edit("sample_data", "sd-0-0-CAM_FRONT-0", {"filename": "../x.jpg"}),
                         "sample_data.json", "outside DATAROOT"),
    "absolute filename": (_edit("sample_data", "sd-0-0-LIDAR_TOP-0", {"filename": "/etc/passwd"}),
                          "sample_data.json", "outside DATAROOT"),
    "chain next": (_edit("sample", "sample-0-0", {"next": "sample-0-2"}), "sample.json", "'prev'"),
    "chain nbr_samples": (_edit("scene", "scene-1", {"nbr_samples": 4}), "scene.json", "'nbr_samples'"),
    "chain last": (_edit("scene", "scene-0", {"last_sample_token": "sample-0-1"}), "scene.json",
                   "'last_sample_token'"),
    "chain first": (_edit("scene", "scene-1", {"first_sample_token": "sample-1-1"}), "scene.json",
                    "'first_sample_token'"),
    "chain order": (_edit("sample", "sample-0-2", {"timestamp": T0}), "sample.json", "'timestamp'"),
    "missing key frame": (_edit("sample_data", "sd-1-2-CAM_BACK-1", {"is_key_frame": False}), "sample.json",
                          "CAM_BACK"),
    "two attributes": (_edit("sample_annotation", "ann-0-0-0", {"attribute_tokens": ["attr-0", "attr-1"]}),
                       "sample_annotation.json", "at most one attribute"),
    "intrinsic last row": (_edit("calibrated_sensor", "cs-CAM_BACK", {"camera_intrinsic": [[1, 0, 0]] * 3}),
                           "calibrated_sensor.json", "'camera_intrinsic'"),
    "duplicate token": (_edit("sample", "sample-0-1", {"token": "sample-0-0"}), "sample.json", "more than one"),
    "empty scene": (_add_empty_scene, "scene.json", "'first_sample_token'"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input(case: str, dataset: Path, tmp_path: Path) -> None:
    mutate, where, what = BAD_CASES[case]
    root = tmp_path / "d"
    shutil.copytree(dataset, root)
    mutate(root)
    with pytest.raises(StageError) as err:  # with a sweep so that sweep files are checked too
        ingest(root, tmp_path / "o.zarr", cfg=dataclasses.replace(Config(), ingest=IngestConfig(cam_sweeps=1)))
    message = str(err.value)
    assert "\n" not in message and where in message and what in message, message
    assert state(tmp_path / "o.zarr") is None  # validation fails before anything is written


# ----------------------------------------------------------------------------- the synthetic world


@pytest.fixture(scope="module")
def synth(tiny_world):
    """The session's shared tiny world (tiny.toml's synth settings), generated and ingested (read-only)."""
    return tiny_world.data, tiny_world.cfg, open_store(tiny_world.ingest)


def test_synth_gt_and_splits_match_devkit(synth) -> None:
    root, cfg, g = synth
    s = cfg.synth
    assert g.attrs["splits"] == [s.train_split, s.val_split]
    assert g.attrs["split_counts"] == {s.train_split: (s.scenes - s.val_scenes) * s.keyframes,
                                       s.val_split: s.val_scenes * s.keyframes}
    assert g["boxes/label/values"].shape[0] > 50
    assert_gt_matches_devkit(root, s.version, g)


def test_synth_depth_matches_renderer(synth) -> None:
    from oracles import render_depth

    _, cfg, g = synth
    off = np.asarray(g["depth/uvd/offsets"][:])
    rel_all = []
    for row in (1, len(off) // 6 - 1):
        for c, cam in enumerate(CAMERAS):
            uvd = read_ragged(g["depth"], "uvd", row * 6 + c, off)
            ref = render_depth(cfg.synth, int(g["samples/scene"][row]), int(g["samples/frame"][row]), cam)
            assert ref.shape == tuple(g["samples/image_hw"][row, c])
            d = ref[np.round(uvd[:, 1]).astype(int), np.round(uvd[:, 0]).astype(int)]
            ok = np.isfinite(d)
            rel_all.append(np.abs(uvd[ok, 2] - d[ok]) / d[ok])
    rel = np.concatenate(rel_all)
    assert len(rel) > 1000 and np.median(rel) < 0.02
    assert np.mean(rel < 0.05) > 0.8  # the rest sit on depth edges (the LiDAR is ~1 m from the cameras)


def test_synth_split_restriction(synth, tmp_path: Path) -> None:
    root, cfg, _ = synth
    ingest(root, tmp_path / "val.zarr", version=cfg.synth.version, split=cfg.synth.val_split, cfg=cfg)
    g = open_store(tmp_path / "val.zarr")
    assert g.attrs["num_samples"] == cfg.synth.val_scenes * cfg.synth.keyframes
    assert set(g["samples/split"][:].tolist()) == {1}


def test_reader_rows_equal_direct_zarr_reads(dataset: Path, tmp_path: Path) -> None:
    """IngestReader (columns read once, one read per row for boxes and LiDAR) against the naive per-key reads."""
    from pipelines.data.reader import BOX_KEYS, SAMPLE_KEYS, IngestReader

    out = tmp_path / "ingest.zarr"
    ingest(dataset, out)
    g, reader = open_store(out), IngestReader(str(out))
    depth_off = g["depth/uvd/offsets"][:]
    n_cams = g["samples/cam_intrinsic"].shape[1]
    for row in range(int(g.attrs["num_samples"])):
        got = reader.sample(row)
        for k in SAMPLE_KEYS:
            np.testing.assert_array_equal(got[k], np.asarray(g[f"samples/{k}"][row]), err_msg=k)
        got_boxes = reader.boxes(row)
        for k in BOX_KEYS:
            np.testing.assert_array_equal(got_boxes[k], read_ragged(g["boxes"], k, row), err_msg=k)
        for cam, uvd in enumerate(reader.lidar_depths(row, n_cams)):
            r = row * n_cams + cam
            np.testing.assert_array_equal(uvd, g["depth/uvd/values"][depth_off[r]:depth_off[r + 1]])
    assert sum(len(u) for u in reader.lidar_depths(0, n_cams)) > 0
