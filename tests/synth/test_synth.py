"""The synthetic nuScenes world: devkit compatibility, determinism, timing, LiDAR/depth/texture consistency."""
import dataclasses
import json
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import project_points
from oracles import preview_size, render_depth
from pipelines.core.config import SynthConfig
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import (
    apply_transform,
    box_corners,
    invert_transform,
    make_transform,
    points_in_boxes,
    quat_to_yaw,
    scale_intrinsic,
)
from pipelines.core.vocabulary import CAMERAS, CATEGORY_TO_DETECTION, DETECTION_CLASSES
from pipelines.data.rig import load_rig, rig_path
from pipelines.synth.preview import write_preview
from pipelines.synth.shapes import SIZE_PRIOR, SIZE_VARIATION
from pipelines.synth.world import build_world, plan_route
from pipelines.synth.writer import TABLES, generate

TINY = SynthConfig(scenes=2, val_scenes=1, keyframes=4, image_scale=0.1, sweeps=1, lidar_azimuths=360,
                   objects=24, structures=16)
HEX32 = re.compile(r"^[0-9a-f]{32}$")


def _generate(root: Path, cfg: SynthConfig) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    generate(root, cfg, StageRun("synth", quiet=True))
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return _generate(tmp_path_factory.mktemp("synth") / "a", TINY)


@pytest.fixture(scope="module")
def tables(data) -> dict:
    return {n: json.loads((data / TINY.version / f"{n}.json").read_text()) for n in TABLES}


@pytest.fixture(scope="module")
def index(tables) -> dict:
    by = {n: {r["token"]: r for r in tables[n]} for n in TABLES}
    sensor = {cs["token"]: by["sensor"][cs["sensor_token"]]["channel"] for cs in tables["calibrated_sensor"]}
    return {"by": by, "channel": {sd["token"]: sensor[sd["calibrated_sensor_token"]] for sd in tables["sample_data"]}}


def _pose(rec: dict) -> np.ndarray:
    return make_transform(np.array(rec["translation"]), np.array(rec["rotation"]))


def _keyframe(tables: dict, index: dict, sample: dict, channel: str) -> dict:
    return next(sd for sd in tables["sample_data"] if sd["sample_token"] == sample["token"] and sd["is_key_frame"]
                and index["channel"][sd["token"]] == channel)


def _lidar_global(data: Path, index: dict, sd: dict) -> np.ndarray:
    """Keyframe LIDAR_TOP points [N, 5] with x, y, z taken to the global frame through the records."""
    by = index["by"]
    pts = np.fromfile(data / sd["filename"], dtype=np.float32).reshape(-1, 5).astype(np.float64)
    p = apply_transform(_pose(by["calibrated_sensor"][sd["calibrated_sensor_token"]]), pts[:, :3])
    pts[:, :3] = apply_transform(_pose(by["ego_pose"][sd["ego_pose_token"]]), p)
    return pts


# ----------------------------------------------------------------------------- devkit
def test_devkit_loads_and_a_gt_submission_scores_one(data, tables, tmp_path):
    pytest.importorskip("nuscenes.eval.detection.evaluate")
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import (
        add_center_dist,
        filter_eval_boxes,
        get_samples_of_custom_split,
        load_gt_of_sample_tokens,
    )
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    nusc = NuScenes(TINY.version, str(data), verbose=False)
    for name in TABLES:
        assert len(getattr(nusc, name)) == len(tables[name]) > 0, name
        for rec in tables[name]:
            assert HEX32.match(rec["token"]) or name == "visibility", (name, rec["token"])
    cfg = config_factory("detection_cvpr_2019")
    tokens = get_samples_of_custom_split(TINY.val_split, nusc)
    assert len(tokens) == TINY.val_scenes * TINY.keyframes
    gt = add_center_dist(nusc, load_gt_of_sample_tokens(nusc, tokens, DetectionBox))
    gt = filter_eval_boxes(nusc, gt, cfg.class_range)
    assert set(b.detection_name for b in gt.all) == set(DETECTION_CLASSES)   # every class is evaluated
    in_rack = _rack_bicycles(tables, tokens)
    assert any(a["num_lidar_pts"] > 0 for a in in_rack)                     # the bike-rack filter has work to do
    kept = {tuple(b.translation) for b in gt.all if b.detection_name == "bicycle"}
    assert not kept & {tuple(a["translation"]) for a in in_rack}
    results = {t: [{"sample_token": t, "translation": list(b.translation), "size": list(b.size),
                    "rotation": list(b.rotation), "velocity": list(b.velocity), "detection_name": b.detection_name,
                    "detection_score": 1.0, "attribute_name": b.attribute_name} for b in gt[t]] for t in tokens}
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    path = tmp_path / "results_nusc.json"
    path.write_text(json.dumps({"meta": meta, "results": results}))
    metrics, _ = DetectionEval(nusc, cfg, str(path), eval_set=TINY.val_split, output_dir=str(tmp_path / "eval"),
                               verbose=False).evaluate()
    assert metrics.mean_ap == pytest.approx(1.0, abs=1e-9)
    assert metrics.nd_score == pytest.approx(1.0, abs=1e-9)


def _rack_bicycles(tables: dict, sample_tokens: list[str]) -> list[dict]:
    """Bicycle annotations of these samples whose centre lies in a bicycle rack of the same sample."""
    cats = {c["token"]: c["name"] for c in tables["category"]}
    inst = {i["token"]: cats[i["category_token"]] for i in tables["instance"]}
    found = []
    for tok in sample_tokens:
        anns = [a for a in tables["sample_annotation"] if a["sample_token"] == tok]
        bikes = [a for a in anns if inst[a["instance_token"]] == "vehicle.bicycle"]
        for r in (a for a in anns if inst[a["instance_token"]] == "static_object.bicycle_rack"):
            if bikes:
                inside = points_in_boxes(np.array([b["translation"] for b in bikes]), np.array([r["translation"]]),
                                         np.array([r["size"]]), quat_to_yaw(np.array([r["rotation"]])))[0]
                found += [b for b, i in zip(bikes, inside) if i]
    return found


def test_layout_and_splits(data, tables):
    root = data / TINY.version
    assert sorted(p.stem for p in root.glob("*.json")) == sorted(TABLES + ("splits",))
    splits = json.loads((root / "splits.json").read_text())
    names = sorted(s["name"] for s in tables["scene"])
    assert sorted(splits[TINY.train_split] + splits[TINY.val_split]) == names
    assert len(splits[TINY.val_split]) == TINY.val_scenes
    for m in tables["map"]:
        mask = cv2.imread(str(data / m["filename"]), cv2.IMREAD_GRAYSCALE)
        assert mask is not None and set(np.unique(mask)) == {0, 255}
    for sd in tables["sample_data"]:
        assert (data / sd["filename"]).is_file()
        assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")


def test_calibration_is_the_rig_scaled(tables, index):
    rig = json.loads(Path(rig_path()).read_text())
    w, h = round(1600 * TINY.image_scale), round(900 * TINY.image_scale)
    for cs in tables["calibrated_sensor"]:
        ch = index["by"]["sensor"][cs["sensor_token"]]["channel"]
        ref = rig["cameras"].get(ch) or rig["lidar"][ch]
        assert cs["translation"] == ref["translation"] and cs["rotation"] == ref["rotation"]
        if ch in CAMERAS:
            k = scale_intrinsic(np.array(ref["camera_intrinsic"]), w / 1600, h / 900)
            np.testing.assert_allclose(cs["camera_intrinsic"], k)
    cams = [sd for sd in tables["sample_data"] if index["channel"][sd["token"]] in CAMERAS]
    assert {(sd["width"], sd["height"]) for sd in cams} == {(w, h)}


# ----------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_other_seed_differs(data, tables, tmp_path):
    again = _generate(tmp_path / "b", TINY)
    other = _generate(tmp_path / "c", dataclasses.replace(TINY, seed=1))
    name = "sample_annotation.json"
    assert (again / TINY.version / name).read_bytes() == (data / TINY.version / name).read_bytes()
    jpg = next(sd["filename"] for sd in tables["sample_data"] if sd["filename"].endswith(".jpg"))
    assert (again / jpg).read_bytes() == (data / jpg).read_bytes()
    def first(root):
        return sorted((root / "samples" / "CAM_FRONT").iterdir())[0].read_bytes()

    def boxes(root):
        return [a["translation"] for a in json.loads((root / TINY.version / name).read_text())]

    assert first(other) != first(data)
    assert boxes(other) != boxes(data)


# ----------------------------------------------------------------------------- timing and chains
def test_cameras_fire_at_their_own_time_with_their_own_pose(tables, index):
    by = index["by"]
    for sample in tables["sample"]:
        lidar = _keyframe(tables, index, sample, "LIDAR_TOP")
        assert lidar["timestamp"] == sample["timestamp"]
        dts = []
        for cam in CAMERAS:
            sd = _keyframe(tables, index, sample, cam)
            assert sd["ego_pose_token"] != lidar["ego_pose_token"]
            assert by["ego_pose"][sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]
            dts.append(sd["timestamp"] - lidar["timestamp"])
        dts = np.abs(np.array(dts))
        assert np.all((dts > 1_000) & (dts < 50_000)) and np.sum(dts > 10_000) >= 4, dts
    for scene in tables["scene"]:
        samples = [s for s in tables["sample"] if s["scene_token"] == scene["token"]]
        assert np.all(np.diff([s["timestamp"] for s in samples]) == 500_000)
        assert all(isinstance(s["timestamp"], int) for s in samples)


def test_prev_next_chains(tables, index):
    by = index["by"]
    chains = {}
    for sd in tables["sample_data"]:
        scene = by["sample"][sd["sample_token"]]["scene_token"]
        chains.setdefault((scene, index["channel"][sd["token"]]), []).append(sd)
    assert len(chains) == TINY.scenes * 7
    for (_, channel), chain in chains.items():
        chain.sort(key=lambda r: r["timestamp"])
        expect = TINY.keyframes + (TINY.keyframes - 1) * (TINY.sweeps if channel in CAMERAS else 0)
        assert len(chain) == expect and chain[0]["prev"] == "" and chain[-1]["next"] == ""
        for a, b in zip(chain[:-1], chain[1:]):
            assert a["next"] == b["token"] and b["prev"] == a["token"]
    for scene in tables["scene"]:
        s, n = by["sample"][scene["first_sample_token"]], 1
        while s["next"]:
            assert by["sample"][s["next"]]["prev"] == s["token"]
            s, n = by["sample"][s["next"]], n + 1
        assert s["token"] == scene["last_sample_token"] and n == scene["nbr_samples"] == TINY.keyframes
    for inst in tables["instance"]:
        a, n = by["sample_annotation"][inst["first_annotation_token"]], 1
        while a["next"]:
            nxt = by["sample_annotation"][a["next"]]
            assert nxt["prev"] == a["token"] and nxt["instance_token"] == inst["token"]
            assert by["sample"][nxt["sample_token"]]["timestamp"] > by["sample"][a["sample_token"]]["timestamp"]
            a, n = nxt, n + 1
        assert a["token"] == inst["last_annotation_token"] and n == inst["nbr_annotations"] >= 2


def test_ego_motion_statistics():
    cfg = SynthConfig(keyframes=20)
    steps, stopped, turned = [], 0, 0
    for scene in range(60):
        route = plan_route(cfg, scene)
        d = np.diff(route.profile.distance(np.arange(cfg.keyframes) * 0.5))
        steps.append(d)
        stopped += bool(np.any(d < 1e-9))
        turned += route.turn is not None
    steps = np.concatenate(steps)
    assert 2.6 < steps.mean() < 3.8                        # the paper's ~3.2 m between keyframes
    assert steps.max() <= cfg.speed_max * 0.5 + 1e-9 and steps.min() >= 0.0
    assert 5 <= stopped <= 30 and 10 <= turned <= 40


def test_tiny_ego_moves_plausibly(tables, index):
    for scene in tables["scene"]:
        samples = [s for s in tables["sample"] if s["scene_token"] == scene["token"]]
        xy = np.array([index["by"]["ego_pose"][_keyframe(tables, index, s, "LIDAR_TOP")["ego_pose_token"]]
                       ["translation"] for s in samples])
        assert np.all(xy[:, 2] == 0.0)
        step = np.linalg.norm(np.diff(xy[:, :2], axis=0), axis=1)
        assert np.all(step <= TINY.speed_max * 0.5 + 1e-6) and 0.3 < step.mean() < 6.5


# ----------------------------------------------------------------------------- sensors vs. geometry
def test_lidar_agrees_with_rendered_depth(data, tables, index):
    sample = [s for s in tables["sample"] if s["scene_token"] == tables["scene"][0]["token"]][1]
    pts = _lidar_global(data, index, _keyframe(tables, index, sample, "LIDAR_TOP"))
    anns = [a for a in tables["sample_annotation"] if a["sample_token"] == sample["token"]]
    inside = points_in_boxes(pts[:, :3], np.array([a["translation"] for a in anns]),
                             np.array([a["size"] for a in anns]) + 0.6,
                             quat_to_yaw(np.array([a["rotation"] for a in anns]))).any(0)
    static = pts[~inside, :3]                                  # ground, buildings, poles: same at camera time
    rel = []
    for cam in CAMERAS:
        sd = _keyframe(tables, index, sample, cam)
        cs = index["by"]["calibrated_sensor"][sd["calibrated_sensor_token"]]
        to_cam = invert_transform(_pose(index["by"]["ego_pose"][sd["ego_pose_token"]]) @ _pose(cs))
        uv, z = project_points(np.array(cs["camera_intrinsic"]), apply_transform(to_cam, static))
        u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        ok = (z > 1.0) & (u >= 0) & (u < sd["width"]) & (v >= 0) & (v < sd["height"])
        depth = render_depth(TINY, 0, 1, cam)
        assert depth.shape == (sd["height"], sd["width"]) and depth.dtype == np.float32
        rel.append(np.abs(depth[v[ok].astype(int), u[ok].astype(int)] - z[ok]) / z[ok])
    rel = np.concatenate(rel)
    assert len(rel) > 1000 and np.median(rel) < 0.02 and np.mean(rel < 0.1) > 0.8, (len(rel), np.median(rel))


def test_texture_is_fixed_in_the_world(data, tables, index):
    """Temporal stereo works: warping keyframe images into the next keyframe through the true depth matches its
    pixels on static surfaces clearly better than through depths 25 % off (where that moves the pixel by more
    than a pixel), so texture is anchored in the world and photometric matching can tell depths apart."""
    samples = [s for s in tables["sample"] if s["scene_token"] == tables["scene"][0]["token"]][1:3]
    anns = [a for a in tables["sample_annotation"] if a["sample_token"] in {s["token"] for s in samples}]
    errors = []
    for cam in CAMERAS:
        sds = [_keyframe(tables, index, s, cam) for s in samples]
        depth = render_depth(TINY, 0, 1, cam).astype(np.float64)
        errors += [_warp_errors(data, index, sds, anns, depth, factor) for factor in (0.75, 1.25)]
    right, wrong, on_ground = (np.concatenate(e) for e in zip(*errors))
    for part in (on_ground, ~on_ground):                       # the road and the buildings alike
        assert part.sum() > 300 and np.median(right[part]) < 0.7 * np.median(wrong[part])


def _warp_errors(data: Path, index: dict, sds: list[dict], anns: list[dict], depth: np.ndarray,
                 factor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|I1 - warp(I2)| (mean over channels) through the true depth and through ``factor`` x depth, at the static
    pixels of I1 where the two warps land more than 1.5 px apart, and whether those pixels are on the ground."""
    cs = index["by"]["calibrated_sensor"][sds[0]["calibrated_sensor_token"]]
    k = np.array(cs["camera_intrinsic"])
    cam2g = [_pose(index["by"]["ego_pose"][sd["ego_pose_token"]]) @ _pose(cs) for sd in sds]
    assert np.linalg.norm(cam2g[0][:3, 3] - cam2g[1][:3, 3]) > 0.3              # the ego really moved
    img_a, img_b = (cv2.imread(str(data / sd["filename"])).astype(np.float32) for sd in sds)
    w, h = sds[0]["width"], sds[0]["height"]
    vv, uu = np.nonzero(np.isfinite(depth) & (depth < 40))
    rays = (np.linalg.inv(k) @ np.stack([uu, vv, np.ones_like(uu)]).astype(np.float64)).T * depth[vv, uu, None]
    true = apply_transform(cam2g[0], rays)
    keep = ~points_in_boxes(true, np.array([a["translation"] for a in anns]), np.array([a["size"] for a in anns])
                            + 1.0, quat_to_yaw(np.array([a["rotation"] for a in anns]))).any(0)
    uvs = []
    for f in (1.0, factor):
        uv, z = project_points(k, apply_transform(invert_transform(cam2g[1]), apply_transform(cam2g[0], rays * f)))
        keep &= (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        uvs.append(uv)
    keep &= np.linalg.norm(uvs[0] - uvs[1], axis=1) > 1.5
    errors = []
    for uv in uvs:
        warped = cv2.remap(img_b, uv[keep, :1].astype(np.float32), uv[keep, 1:].astype(np.float32), cv2.INTER_LINEAR)
        errors.append(np.abs(img_a[vv[keep], uu[keep]] - warped[:, 0]).mean(1))
    return errors[0], errors[1], np.abs(true[keep, 2]) < 0.02


# ----------------------------------------------------------------------------- annotations
def test_every_class_in_the_default_world():
    cfg = SynthConfig()
    world = build_world(cfg, 0)
    classes = Counter(CATEGORY_TO_DETECTION.get(t.category) for t in world.things)
    assert set(DETECTION_CLASSES) <= set(classes)
    assert sum(classes[c] for c in DETECTION_CLASSES) >= 0.9 * cfg.objects
    cats = {t.category for t in world.things}
    assert {"static_object.bicycle_rack", "human.pedestrian.wheelchair", "movable_object.pushable_pullable"} <= cats


def test_annotations_are_consistent(data, tables, index):
    by = index["by"]
    cats = {c["token"]: c["name"] for c in tables["category"]}
    attrs = {a["token"]: a["name"] for a in tables["attribute"]}
    inst_cat = {i["token"]: cats[i["category_token"]] for i in tables["instance"]}
    lidar = {s["token"]: _lidar_global(data, index, _keyframe(tables, index, s, "LIDAR_TOP"))
             for s in tables["sample"]}
    zero, levels = 0, Counter()
    for a in tables["sample_annotation"]:
        w, l, h = a["size"]
        assert abs(a["translation"][2] - h / 2) < 1e-9                       # on the ground
        n = points_in_boxes(lidar[a["sample_token"]][:, :3], np.array([a["translation"]]), np.array([a["size"]]),
                            quat_to_yaw(np.array([a["rotation"]])))[0].sum()
        assert n == a["num_lidar_pts"] and a["num_radar_pts"] == 0
        zero += n == 0
        levels[a["visibility_token"]] += 1
        cat = inst_cat[a["instance_token"]]
        det = CATEGORY_TO_DETECTION.get(cat)
        names = [attrs[t] for t in a["attribute_tokens"]]
        if det in ("car", "truck", "bus", "trailer", "construction_vehicle", "traffic_cone", "barrier"):
            ratio = np.array(a["size"]) / np.array(SIZE_PRIOR[det])
            assert np.all(np.abs(ratio - 1) <= SIZE_VARIATION + 1e-9), (det, ratio)
        speed, uniform = _speed(by, a)
        if det in ("traffic_cone", "barrier") or cat in ("static_object.bicycle_rack",
                                                         "movable_object.pushable_pullable"):
            assert names == []
        elif det in ("bicycle", "motorcycle"):
            assert names in (["cycle.with_rider"], ["cycle.without_rider"])
        elif cat.startswith("vehicle."):
            assert len(names) == 1 and names[0] in ("vehicle.moving", "vehicle.stopped", "vehicle.parked")
            assert not uniform or (names[0] == "vehicle.moving") == (speed > 0.2), (names, speed)
        else:
            assert cat.startswith("human.pedestrian") and len(names) == 1 and names[0].startswith("pedestrian.")
            assert not uniform or (names[0] == "pedestrian.moving") == (speed > 0.2), (names, speed)
    assert zero > 0                                                          # some far or hidden boxes
    assert levels["1"] > 0 and levels["4"] > 0


def _speed(by: dict, ann: dict) -> tuple[float, bool]:
    """Centred-difference speed of an annotation along its instance (as the devkit derives velocity), and
    whether the motion is uniform over that interval (so the instantaneous attribute must agree with it)."""
    first = by["sample_annotation"][ann["prev"]] if ann["prev"] else ann
    last = by["sample_annotation"][ann["next"]] if ann["next"] else ann
    dt = (by["sample"][last["sample_token"]]["timestamp"] - by["sample"][first["sample_token"]]["timestamp"]) / 1e6
    steps = [np.linalg.norm(np.subtract(q["translation"], p["translation"])[:2])
             for p, q in ((first, ann), (ann, last)) if p is not q]
    speed = float(np.linalg.norm(np.subtract(last["translation"], first["translation"])[:2]) / dt)
    return speed, len(steps) == 2 and abs(steps[0] - steps[1]) < 0.02


def test_bicycle_rack_holds_bicycles(tables):
    assert len(_rack_bicycles(tables, [s["token"] for s in tables["sample"]])) >= 2


# ----------------------------------------------------------------------------- preview and errors
def test_preview_contact_sheet(data, tmp_path):
    out = write_preview(data, TINY.version, tmp_path / "preview.png", sample_index=1)
    img = cv2.imread(str(out))
    assert img is not None and (img.shape[1], img.shape[0]) == preview_size()
    assert img.std() > 10
    with pytest.raises(StageError):
        write_preview(data, TINY.version, tmp_path / "x.png", sample_index=10_000)


def test_bad_config_is_a_stage_error(tmp_path):
    with pytest.raises(StageError, match="val_scenes"):
        generate(tmp_path, dataclasses.replace(TINY, val_scenes=5), StageRun("synth", quiet=True))
    with pytest.raises(StageError, match="speed_min"):
        generate(tmp_path, dataclasses.replace(TINY, speed_min=20.0), StageRun("synth", quiet=True))


def test_rig_times_follow_the_lidar_sweep():
    rig = load_rig(0.2)
    offsets = {c.name: c.time_offset for c in rig.cameras}
    assert all(-0.05 < o < 0 for o in offsets.values())
    order = sorted(offsets, key=offsets.get)               # clockwise from the front left
    assert order == ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT"]


def test_boxes_never_overlap_and_stand_on_the_map(data, tables):
    """Placement: no two annotated boxes intersect in plan view (bicycles in their rack excepted), and
    every annotated object stands on the drivable surface or sidewalk of its scene's map mask."""
    from pipelines.synth.layout import rects_overlap

    cats = {c["token"]: c["name"] for c in tables["category"]}
    inst = {i["token"]: cats[i["category_token"]] for i in tables["instance"]}
    scene_of = {s["token"]: s["scene_token"] for s in tables["sample"]}
    log_of = {s["token"]: s["log_token"] for s in tables["scene"]}
    masks = {m["log_tokens"][0]: cv2.imread(str(data / m["filename"]), cv2.IMREAD_GRAYSCALE) for m in tables["map"]}
    for sample in tables["sample"]:
        anns = [a for a in tables["sample_annotation"] if a["sample_token"] == sample["token"]]
        anns = [a for a in anns if inst[a["instance_token"]] != "static_object.bicycle_rack"]
        xy = np.array([a["translation"][:2] for a in anns])
        corners = box_corners(np.array([a["translation"] for a in anns]), np.array([a["size"] for a in anns]),
                              quat_to_yaw(np.array([a["rotation"] for a in anns])))[:, [0, 1, 5, 4], :2]
        hit = rects_overlap(corners[:, None], corners[None])
        np.fill_diagonal(hit, False)
        assert not hit.any(), [inst[anns[i]["instance_token"]] for i in np.argwhere(hit)[0]]
        mask = masks[log_of[scene_of[sample["token"]]]]
        col, row = np.floor(xy[:, 0] / 0.1).astype(int), mask.shape[0] - 1 - np.floor(xy[:, 1] / 0.1).astype(int)
        assert np.all(mask[row, col] == 255)
