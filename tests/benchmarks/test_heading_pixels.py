"""benchmarks/probes/heading_pixels.py: the end face towards the camera, the crops and labels of one image, and
scene-out scoring that separates what is separable."""
import sys

import numpy as np

from conftest import REPO
from pipelines.core.vocabulary import CLASS_INDEX

sys.path.insert(0, str(REPO / "benchmarks" / "probes"))
from heading_pixels import end_faces, face_patches, scene_out  # noqa: E402

CAR, CONE = CLASS_INDEX["car"], CLASS_INDEX["traffic_cone"]


def _boxes(yaws, centres, labels):
    n = len(yaws)
    return {"center": np.array(centres, dtype=float), "size": np.tile([1.9, 4.6, 1.7], (n, 1)),
            "yaw": np.array(yaws, dtype=float), "velocity": np.zeros((n, 2)), "label": np.array(labels)}


def test_end_faces_are_the_ends_towards_the_origin():
    boxes = _boxes([0.0, np.pi], [[10, 0, 0.85], [10, 0, 0.85]], [CAR, CAR])
    faces = end_faces(boxes, np.zeros(2))                      # the first shows its back, the second its front
    np.testing.assert_allclose(faces[:, :, 0], 10 - 2.3)       # both: the end nearer the origin, x = 7.7
    assert faces.shape == (2, 4, 3)


def test_face_patches_crop_what_the_camera_sees_end_on():
    k = np.array([[100.0, 0, 160], [0, 100.0, 90], [0, 0, 1]])
    cam2bev = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1.0]])   # looking along +x
    image = np.zeros((180, 320, 3), np.uint8)
    image[:, :160] = 255                                        # the left half white
    boxes = _boxes([0.0, np.pi, np.pi / 2, 0.0, 0.0], [[12, 2, 0.85], [12, -2, 0.85], [12, 0, 0.85], [80, 0, 0.85],
                                                       [10, 0, 0.5]], [CAR, CAR, CAR, CAR, CONE])
    x, y, cls, dist = face_patches(image, k, cam2bev, boxes, crop=4, max_range=40.0)
    # kept: the car going away on the left (its back, white) and the one coming on the right (its front, black);
    # the side view, the far car and the cone are left out
    assert list(y) == [1, 0] and list(cls) == [CAR, CAR] and x.shape == (2, 48)
    assert x[0].mean() > 0.9 and x[1].mean() < 0.1 and np.allclose(dist, np.hypot(12, 2))


def test_scene_out_scores_every_fold_on_a_probe_fitted_elsewhere():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 400)
    x = np.c_[y + rng.normal(0, 0.3, 400), rng.normal(0, 1, (400, 3))]
    pred, fitted = scene_out(x, y, np.repeat(np.arange(8), 50), folds=4)
    assert (pred >= 0).all() and (pred == y).mean() > 0.9 and fitted > 0.9
    noise, _ = scene_out(rng.normal(0, 1, (400, 4)), y, np.repeat(np.arange(8), 50), folds=4)
    assert abs((noise == y).mean() - 0.5) < 0.1
