"""`sfcli eval`: end-to-end parity with nuscenes-devkit 1.2.0 on a synthetic dataset, outputs, refusals.

The session's shared tiny world (``tiny_world`` in conftest.py: tiny.toml's world, generated and ingested) is the
dataset. Each submission is written as a devkit JSON
file and evaluated twice: by ``run_eval(..., submission=path)`` and by the devkit's own ``DetectionEval`` on
the dataset's tables (custom split from ``splits.json``); every summary metric and every metric-data curve
must agree to 1e-6.
"""
from __future__ import annotations

import json
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.evaluate import DetectionEval

from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import matrix_to_quat, quat_to_matrix, rot_z
from pipelines.core.stores import open_store, read_ragged
from pipelines.core.vocabulary import ATTRIBUTE_NAMES, DETECTION_CLASSES
from pipelines.data.splits import split_rows
from pipelines.evaluation.heldout import HeldOutSplit, devkit_box_order, gt_from_ingest
from pipelines.evaluation.metrics import CYCLES, EvalBoxes
from pipelines.evaluation.plots import GT_COLOUR
from pipelines.evaluation.report import run_eval
from pipelines.evaluation.submission import submission_dict

TOL = 1e-6
SUMMARY_KEYS = ("label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores", "nd_score",
                "cfg")


# ----------------------------------------------------------------------------- the world
@pytest.fixture(scope="module")
def world(tiny_world) -> types.SimpleNamespace:
    """The shared tiny world (read-only), its val rows, GT and devkit tables."""
    cfg, root, url = tiny_world.cfg, tiny_world.data, tiny_world.ingest
    store = open_store(url)
    rows = split_rows(store, None, "val")
    gt, racks, ego, tokens = gt_from_ingest(store, rows)
    nusc = NuScenes(cfg.synth.version, str(root), verbose=False)
    return types.SimpleNamespace(root=root, url=url, store=store, val=cfg.synth.val_split, rows=rows, gt=gt,
                                 racks=racks, ego=ego, tokens=tokens, nusc=nusc)


def test_world_has_every_filter_case(world) -> None:
    gt = world.gt
    assert len(world.tokens) >= 4 and len(world.racks) > 0
    assert set(gt.label.tolist()) == set(range(len(DETECTION_CLASSES)))
    assert (gt.num_pts == 0).any()                               # zero-point GT (dropped by the filter)
    assert np.isin(gt.label, CYCLES).any()


# ----------------------------------------------------------------------------- comparison
def close(ours: object, theirs: object, where: str = "") -> None:
    """Nested dicts / lists / numbers equal within TOL (NaN == NaN), same keys in the same order."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict) and list(ours) == list(theirs), where
        for key in theirs:
            close(ours[key], theirs[key], f"{where}/{key}")
    elif isinstance(theirs, str):
        assert ours == theirs, where
    elif isinstance(theirs, list):
        a, b = np.asarray(ours, dtype=float), np.asarray(theirs, dtype=float)
        assert a.shape == b.shape and np.allclose(a, b, rtol=0, atol=TOL, equal_nan=True), where
    else:
        a, b = float(ours), float(theirs)
        assert (np.isnan(a) and np.isnan(b)) or abs(a - b) <= TOL, f"{where}: {a} vs {b}"


def devkit_eval(world, path: Path, out: Path) -> tuple[dict, dict]:
    """The devkit's summary and metric details for a submission file (JSON round-tripped like ours)."""
    metrics, data = DetectionEval(world.nusc, config_factory("detection_cvpr_2019"), str(path), eval_set=world.val,
                                  output_dir=str(out), verbose=False).evaluate()
    return json.loads(json.dumps(metrics.serialize())), json.loads(json.dumps(data.serialize()))


def assert_parity(world, path: Path, out: Path, renders: int = 0) -> dict:
    """run_eval and DetectionEval agree on every metric and curve of the submission at ``path``."""
    summary = run_eval(world.url, out / "ours", None, StageRun("eval", quiet=True), submission=path,
                       renders=renders)
    written = json.loads((out / "ours" / "metrics_summary.json").read_text())
    details = json.loads((out / "ours" / "metrics_details.json").read_text())
    theirs, their_details = devkit_eval(world, path, out / "devkit")
    for key in SUMMARY_KEYS:
        close(written[key], theirs[key], key)
    close(details, their_details, "details")
    assert summary["nd_score"] == written["nd_score"] and written["meta"] == json.loads(path.read_text())["meta"]
    return written


def write(path: Path, sub: dict) -> Path:
    path.write_text(json.dumps(sub))
    return path


# ----------------------------------------------------------------------------- submissions
def with_yaw(rotation: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
    """Quaternions ``[N, 4]`` turned by ``dyaw [N]`` about the global z axis."""
    return matrix_to_quat(rot_z(dyaw) @ quat_to_matrix(rotation)).reshape(-1, 4)


def boxes(gt: EvalBoxes, rows: np.ndarray, translation=None, size=None, rotation=None, velocity=None,
          attribute=None, score=None, label=None, sample=None) -> EvalBoxes:
    """Prediction rows from GT ``rows`` with some columns replaced."""
    g = gt.select(rows)
    pick = lambda new, old: old if new is None else new  # noqa: E731
    return EvalBoxes(gt.sample_tokens, pick(sample, g.sample), pick(translation, g.translation), pick(size, g.size),
                     pick(rotation, g.rotation), pick(label, g.label), pick(velocity, g.velocity),
                     pick(attribute, g.attribute), pick(score, np.full(len(g), 0.5)))


def concat(parts: list[EvalBoxes]) -> EvalBoxes:
    cols = ("sample", "translation", "size", "rotation", "label", "velocity", "attribute", "score")
    return EvalBoxes(parts[0].sample_tokens, *[np.concatenate([getattr(p, c) for p in parts]) for c in cols])


def in_file_order(pred: EvalBoxes, sample_order: np.ndarray) -> dict:
    """Submission dict listing samples in ``sample_order`` (rows keep their order within a sample)."""
    rank = np.argsort(sample_order)
    return submission_dict(pred.select(np.argsort(rank[pred.sample], kind="stable")))


def fixed_perturbation(gt: EvalBoxes) -> EvalBoxes:
    """Every GT moved, resized, turned, with other velocities, every third attribute changed, ranked scores."""
    n = len(gt)
    attr = np.where((np.arange(n) % 3 == 0) & (gt.attribute >= 0), (gt.attribute + 1) % len(ATTRIBUTE_NAMES),
                    gt.attribute)
    return boxes(gt, np.arange(n), translation=gt.translation + [0.4, -0.35, 0.1], size=gt.size * 1.1,
                 rotation=with_yaw(gt.rotation, np.full(n, 0.25)), velocity=np.nan_to_num(gt.velocity) + [0.5, -0.5],
                 attribute=attr, score=np.linspace(0.95, 0.05, n))


def random_submission(world, seed: int) -> dict:
    """Dropped, jittered and added boxes, cycles in and beside racks, tied scores, an empty sample, shuffled order."""
    rng = np.random.default_rng(seed)
    gt, racks, s = world.gt, world.racks, len(world.tokens)
    keep = np.flatnonzero(rng.random(len(gt)) < 0.8)
    n = len(keep)
    sigma = rng.choice([0.1, 0.5, 1.5], n)[:, None]
    kept = boxes(gt, keep, translation=gt.translation[keep] + rng.normal(0, 1, (n, 3)) * sigma,
                 size=gt.size[keep] * rng.uniform(0.8, 1.25, (n, 3)),
                 rotation=with_yaw(gt.rotation[keep], rng.normal(0, 0.3, n) + np.where(rng.random(n) < 0.1, np.pi, 0)),
                 velocity=np.nan_to_num(gt.velocity[keep]) + rng.normal(0, 0.5, (n, 2)),
                 attribute=np.where(rng.random(n) < 0.2, rng.integers(-1, len(ATTRIBUTE_NAMES), n), gt.attribute[keep]),
                 score=np.round(rng.uniform(0, 1, n), 1))
    m = 40
    fp_sample = rng.integers(0, s, m)
    fp = EvalBoxes(gt.sample_tokens, fp_sample,                                   # some beyond every class range
                   np.c_[world.ego[fp_sample, :2] + rng.uniform(-65, 65, (m, 2)), rng.uniform(-1, 2, m)],
                   rng.uniform(0.3, 5, (m, 3)), matrix_to_quat(rot_z(rng.uniform(-np.pi, np.pi, m))).reshape(-1, 4),
                   rng.integers(0, len(DETECTION_CLASSES), m), rng.normal(0, 3, (m, 2)),
                   rng.integers(-1, len(ATTRIBUTE_NAMES), m), np.round(rng.uniform(0, 1, m), 1))
    k = len(racks)
    offset = np.c_[rng.choice([0.0, 0.3, 6.0], k), np.zeros((k, 2))]            # inside, inside, beside the rack
    cycles = EvalBoxes(gt.sample_tokens, racks.sample, racks.translation + offset, np.tile([0.6, 1.8, 1.2], (k, 1)),
                       racks.rotation, rng.choice(list(CYCLES), k), np.zeros((k, 2)), np.full(k, -1),
                       np.round(rng.uniform(0, 1, k), 1))
    pred = concat([kept, fp, cycles])
    pred = pred.select(rng.permutation(len(pred)))
    pred = pred.select(pred.sample != rng.integers(0, s))                       # one sample without predictions
    return in_file_order(pred, rng.permutation(s))


# ----------------------------------------------------------------------------- parity
@pytest.mark.parametrize("zero_point_gt", [True, False])
def test_gt_equal_submission(world, tmp_path: Path, zero_point_gt: bool) -> None:
    rows = np.flatnonzero(zero_point_gt | (world.gt.num_pts > 0))
    sub = submission_dict(boxes(world.gt, rows))                              # every score tied at 0.5
    written = assert_parity(world, write(tmp_path / "gt.json", sub), tmp_path)
    assert all(written["tp_errors"][m] == 0 for m in ("trans_err", "scale_err", "orient_err", "vel_err"))
    # Copies of GT without LiDAR points are false positives (that GT is filtered out, they are not).
    assert (written["mean_ap"] < 0.95) if zero_point_gt else (written["mean_ap"] == pytest.approx(1.0, abs=1e-12))


def test_fixed_perturbations(world, tmp_path: Path) -> None:
    sub = in_file_order(fixed_perturbation(world.gt), np.arange(len(world.tokens))[::-1])
    written = assert_parity(world, write(tmp_path / "fixed.json", sub), tmp_path)
    assert written["tp_errors"]["trans_err"] == pytest.approx(np.hypot(0.4, 0.35))
    assert 0.5 < written["mean_ap"] < 1 and written["tp_errors"]["scale_err"] > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_submissions(world, tmp_path: Path, seed: int) -> None:
    sub = random_submission(world, seed)
    assert any(not v for v in sub["results"].values())
    written = assert_parity(world, write(tmp_path / f"random{seed}.json", sub), tmp_path, renders=2 if seed else 0)
    assert 0 < written["mean_ap"] < 1


def test_tied_scores_follow_the_devkit_sample_order(world) -> None:
    gt = world.gt
    rows = np.r_[np.flatnonzero(gt.sample == 1)[:1], np.flatnonzero(gt.sample == 0)[:1]]
    pred = boxes(gt, rows)
    assert devkit_box_order(pred, "mini_val").sample.tolist() == [1, 0]       # predefined split: file order
    assert devkit_box_order(pred, world.val).sample.tolist() == [0, 1]        # custom split: split order


# ----------------------------------------------------------------------------- decoded predictions
def bev_predictions(world) -> list[dict]:
    """The GT with LiDAR points of each val sample as BEV-frame decoded boxes (torch, as decode.decode gives)."""
    b, out = world.store["boxes"], []
    for row in world.rows:
        seen = read_ragged(b, "num_pts", int(row)) > 0
        f = {name: read_ragged(b, name, int(row))[seen] for name in ("center", "size", "yaw", "velocity", "label")}
        n = len(f["label"])
        out.append({"center": torch.tensor(f["center"]), "size": torch.tensor(f["size"]),
                    "yaw": torch.tensor(f["yaw"]), "velocity": torch.tensor(np.nan_to_num(f["velocity"])),
                    "label": torch.tensor(f["label"].astype(np.int64)),
                    "score": torch.linspace(0.9, 0.3, n, dtype=torch.float64) if n else torch.zeros(0)})
    return out


def test_decoded_gt_gives_map_one(world, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "decoded"
    summary = run_eval(world.url, out, None, StageRun("eval"), preds=bev_predictions(world), renders=4)
    assert summary["mean_ap"] == pytest.approx(1.0, abs=1e-12)
    assert summary["meta"]["use_camera"] is True and summary["meta"]["use_lidar"] is False
    assert summary["tp_errors"]["trans_err"] < 1e-9 and summary["tp_errors"]["scale_err"] < 1e-12
    assert summary["tp_errors"]["orient_err"] < 1e-9
    printed = capsys.readouterr().err
    assert "barrier" in printed and "NDS" in printed and f"{summary['nd_score']:.4f}" in printed
    path = out / "results_nusc.json"
    loaded, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_camera"] is True and meta["use_lidar"] is False
    seen = world.gt.select(world.gt.num_pts > 0)
    assert set(loaded.sample_tokens) == set(world.tokens) and len(loaded.all) == len(seen)
    np.testing.assert_allclose([b.translation for b in loaded.all], seen.translation, atol=1e-9)
    theirs, _ = devkit_eval(world, path, tmp_path / "devkit")
    for key in SUMMARY_KEYS:
        close(summary[key], theirs[key], key)


def test_held_out_scores_equal_the_eval_stage(world, tmp_path: Path) -> None:
    """What ``train --eval-every`` logs is what ``sfcli eval`` reports, for GT-equal and for perturbed predictions."""
    perfect = bev_predictions(world)
    shifted = [{**p, "center": p["center"] + torch.tensor([0.7, -0.4, 0.0], dtype=p["center"].dtype)}
               for p in perfect]
    for k, preds in enumerate((perfect, shifted)):
        summary = run_eval(world.url, tmp_path / f"e{k}", None, StageRun("eval", quiet=True), preds=preds)
        scores = HeldOutSplit(world.store).scores(preds)
        assert scores["mean_ap"] == summary["mean_ap"] and scores["nd_score"] == summary["nd_score"]
        assert {m: scores[m] for m in summary["tp_errors"]} == summary["tp_errors"]
    assert HeldOutSplit(world.store).scores(perfect)["mean_ap"] == pytest.approx(1.0, abs=1e-12)
    assert 0.3 < HeldOutSplit(world.store).scores(shifted)["trans_err"] < 1.0


def test_decoded_empty_sample_is_written(world, tmp_path: Path) -> None:
    preds = bev_predictions(world)
    preds[1] = {k: v[:0] for k, v in preds[1].items()}
    run_eval(world.url, tmp_path, None, StageRun("eval", quiet=True), preds=preds, renders=0)
    results = json.loads((tmp_path / "results_nusc.json").read_text())["results"]
    assert set(results) == set(world.tokens) and results[world.tokens[1]] == []
    with pytest.raises(ValueError, match="3 prediction sets for 4 samples"):
        run_eval(world.url, tmp_path, None, StageRun("eval", quiet=True), preds=preds[:3], renders=0)


def png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, path
    return img


def test_plots_and_renders(world, tmp_path: Path) -> None:
    sub = in_file_order(fixed_perturbation(world.gt), np.arange(len(world.tokens)))
    out = tmp_path / "ours"
    run_eval(world.url, out, None, StageRun("eval", quiet=True), submission=write(tmp_path / "s.json", sub),
             renders=3)
    for name in ("pr_curves.png", "tp_errors.png"):
        img = png(out / "plots" / name)
        assert img.shape[0] >= 500 and img.shape[1] >= 1500 and img.std() > 20
        packed = (img[..., 0].astype(np.int32) << 16) | (img[..., 1].astype(np.int32) << 8) | img[..., 2]
        assert len(np.unique(packed)) > 50                                  # curves / bars in several colours
    renders = sorted((out / "renders").glob("*.png"))
    assert len(renders) == 3 and renders[0].name == f"00_{world.tokens[0]}.png"
    for p in renders:
        img = png(p).astype(int)
        green = (np.abs(img - GT_COLOUR).sum(-1) < 30).sum()
        coloured = ((img[..., 2] - img[..., 1]) > 80).sum()                # plasma reds / oranges of predictions
        assert img.shape == (800, 800, 3) and green > 200 and coloured > 200
    assert not (out / "results_nusc.json").exists()                         # only written for decoded predictions


# ----------------------------------------------------------------------------- store reading and refusals
def test_gt_from_ingest_matches_rows(world) -> None:
    b = world.store["boxes"]
    for k, row in enumerate(world.rows):
        mine = world.gt.select(world.gt.sample == k)
        np.testing.assert_array_equal(mine.translation, read_ragged(b, "center_global", int(row)))
        np.testing.assert_array_equal(mine.rotation, read_ragged(b, "rotation_global", int(row)))
        np.testing.assert_array_equal(mine.num_pts, read_ragged(b, "num_pts", int(row)))
        np.testing.assert_array_equal(world.ego[k], world.store["samples/lidar_ego2global"][int(row)][:3, 3])
    assert world.tokens == [str(t) for t in world.store["samples/token"][:][world.rows]]
    np.testing.assert_array_equal(world.racks.translation,
                                  np.concatenate([read_ragged(world.store["racks"], "center_global", int(r))
                                                  for r in world.rows]))


def test_split_selection(world) -> None:
    split = np.asarray(world.store["samples/split"][:])
    val = world.store.attrs["splits"].index(world.val)
    np.testing.assert_array_equal(world.rows, np.flatnonzero(split == val))
    train = world.store.attrs["splits"][1 - val]
    np.testing.assert_array_equal(split_rows(world.store, train, "val"), np.flatnonzero(split != val))
    with pytest.raises(StageError, match=f"--split nope: .*{world.val}"):
        split_rows(world.store, "nope", "val")


def test_refusals(world, tmp_path: Path) -> None:
    sub = submission_dict(boxes(world.gt, np.arange(len(world.gt))))
    missing = world.tokens[2]
    results = {t: v for t, v in sub["results"].items() if t != missing}
    path = write(tmp_path / "missing.json", {**sub, "results": results})
    run = StageRun("eval", quiet=True)
    with pytest.raises(StageError) as err:
        run_eval(world.url, tmp_path / "o", None, run, submission=path)
    assert str(path) in str(err.value) and missing in str(err.value) and "\n" not in str(err.value)
    unknown = write(tmp_path / "unknown.json", {**sub, "results": {**sub["results"], "not-a-token": []}})
    with pytest.raises(StageError, match="not-a-token"):
        run_eval(world.url, tmp_path / "o", None, run, submission=unknown)
    with pytest.raises(StageError, match="exactly one"):
        run_eval(world.url, tmp_path / "o", None, run)
    with pytest.raises(StageError, match="exactly one"):
        run_eval(world.url, tmp_path / "o", None, run, preds=[], submission=path)
    with pytest.raises(StageError, match="ingest"):
        run_eval(str(tmp_path / "no.zarr"), tmp_path / "o", None, run, submission=path)
