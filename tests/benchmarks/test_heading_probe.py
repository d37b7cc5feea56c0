"""benchmarks/probes/heading_probe.py: which cars count as end-on and which end shows, where a point lands on the
feature map, that the probe separates what is separable and not noise, and the CLI on the tiny pipeline."""
import json
import subprocess
import sys

import numpy as np

from conftest import REPO
from pipelines.core.vocabulary import CLASS_INDEX

sys.path.insert(0, str(REPO / "benchmarks" / "probes"))
from heading_probe import LAYERS, accuracy, end_on, fit_probe, image_cells  # noqa: E402

CAR, PED = CLASS_INDEX["car"], CLASS_INDEX["pedestrian"]


def test_end_on_keeps_cars_facing_along_the_ray_and_labels_the_end_that_shows():
    boxes = {"center": np.array([[10.0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 0, 0], [10, 0, 0], [45, 0, 0],
                                 [-10, 10, 0]]),
             "yaw": np.array([0.0, np.pi, np.pi / 2, np.pi / 2, 0.0, 0.0, -np.pi / 4]),
             "label": np.array([CAR, CAR, CAR, CAR, PED, CAR, CAR])}
    idx, lab = end_on(boxes, np.zeros(2), max_range=40.0)
    # ahead going away (its back), ahead coming (its front), left going away, behind-left coming at the ego; the
    # side view, the pedestrian and the car beyond 40 m are left out
    assert idx.tolist() == [0, 1, 2, 6] and lab.tolist() == [1, 0, 1, 0]
    idx, lab = end_on(boxes, np.array([20.0, 0.0]), max_range=40.0)  # seen from beyond them: the ends swap
    assert lab[:2].tolist() == [0, 1]


def test_image_cells_projects_through_the_camera_and_the_image_transform():
    cam2bev = np.eye(4)
    cam2bev[:3, :3] = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera z along BEV +x, x along -y
    k = np.array([[100.0, 0, 160], [0, 100, 64], [0, 0, 1]])
    pts = np.array([[10.0, 0, 0], [10, 5, 0], [-10, 0, 0], [10, 0, -3]])
    rc = image_cells(pts, cam2bev, k, np.eye(3), (8, 20))
    assert rc.tolist() == [[4, 10], [4, 6], [-1, -1], [5, 10]]  # centre; 50 px left; behind; 30 px lower (v 94)
    half = np.diag([0.5, 0.5, 1.0])  # an image transform halving the pixels
    assert image_cells(pts[:1], cam2bev, k, half, (8, 20)).tolist() == [[2, 5]]


def test_the_probe_separates_a_separable_cue_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 8))
    y = (x[:, 3] > 0).astype(np.int64)
    probe = fit_probe(x[:200], y[:200])
    assert accuracy(probe, x[200:], y[200:])["balanced_accuracy"] > 0.95
    noise = rng.integers(0, 2, 400)
    probe = fit_probe(x[:200], noise[:200])
    held = accuracy(probe, x[200:], noise[200:])
    assert 0.35 < held["balanced_accuracy"] < 0.65 and held["n"] == 200
    assert held["majority"] == round(max(noise[200:].mean(), 1 - noise[200:].mean()), 4)


def test_the_balanced_accuracy_is_the_mean_of_the_two_recalls():
    """A hand-set probe (no scaling, weight 1 on the one feature, no bias): it says "back" where x > 0."""
    x = np.array([[0.9], [0.2], [-0.3], [-0.8], [0.5]])
    back = np.array([1, 0, 0, 0, 1])
    got = accuracy((np.zeros(1), np.ones(1), np.array([1.0, 0.0])), x, back)
    assert got["accuracy"] == 0.8 and got["balanced_accuracy"] == round((1.0 + 2 / 3) / 2, 4)
    assert got["n"] == 5 and got["majority"] == 0.6


def test_cli_probes_a_phase_one_checkpoint(tiny_pipeline, tmp_path):
    out = tmp_path / "probe.json"
    res = subprocess.run([sys.executable, str(REPO / "benchmarks" / "probes" / "heading_probe.py"), "--ingest",
                          str(tiny_pipeline.ingest), "--encoder", str(tiny_pipeline.encoder), "--train-every", "1",
                          "--out", str(out)], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads(out.read_text())
    run = doc["runs"][0]
    assert set(run["layers"]) == set(LAYERS) and doc["provenance"]["precision"] == "float32"
    assert all(v["train"]["n"] >= 0 and v["val"]["n"] >= 0 for v in run["layers"].values())
