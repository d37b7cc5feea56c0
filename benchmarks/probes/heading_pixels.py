"""How much of an object's front/back shows in the pixels alone: a linear probe on small crops of its end face.

    python benchmarks/probes/heading_pixels.py --ingest world2=W2/ingest.zarr world3=W3/ingest.zarr \\
        [--every 2] [--folds 4] [--max-range 40] [--out OUT.json]

No network is involved. For every annotated object of a class with a front and a back (not cones or barriers)
that has LiDAR points, lies within ``--max-range`` m and is seen end-on by a camera (its heading within 45° of
the ray: ``heading.SIDE_VIEW``), the end face towards that camera is projected into its image (the recorded
JPEG, at the recorded size) and its window resized to a ``--crop`` x ``--crop`` RGB patch; the label is which end
shows (1: its back). Per class, an L2 logistic regression is fitted and scored scene-out: every ``--every``-th
keyframe of every scene (both splits), the scenes dealt into ``--folds`` folds, each fold scored by the probe
fitted on the others; the balanced accuracy (mean of the two ends' recalls) of the pooled out-of-fold answers is
reported in all and by distance band, beside the mean in-fold (fitted) score. Each ``NAME=STORE`` is one world
(or one real dataset) and is probed on its own; the same seed's worlds hold the same boxes, so their numbers
differ by appearance only, and world 1 (no cues at all) measures what the context alone gives away
(docs/experiments/heading.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402
from heading_probe import accuracy, fit_probe  # noqa: E402

from pipelines.core import stores  # noqa: E402
from pipelines.core.geometry import apply_transform, box_corners, invert_transform  # noqa: E402
from pipelines.core.vocabulary import DETECTION_CLASSES  # noqa: E402
from pipelines.data.reader import IngestReader  # noqa: E402
from pipelines.evaluation.heading import SIDE_VIEW, relative_yaw  # noqa: E402

CLASSES = tuple(c for c in DETECTION_CLASSES if c not in ("traffic_cone", "barrier"))
BANDS = ((0.0, 20.0), (20.0, 40.0))
MIN_PIXELS = 4            # the end face's window must be at least this many pixels each way


def end_faces(boxes: dict, origin: np.ndarray) -> np.ndarray:
    """The four corners ``[M, 4, 3]`` of each box's end face towards ``origin [2]`` (front if its front shows)."""
    corners = box_corners(boxes["center"], boxes["size"], boxes["yaw"])                     # M x 8 x 3
    back = np.abs(relative_yaw(boxes["yaw"], boxes["center"][:, :2], origin)) < np.pi / 2  # M
    local_x = np.einsum("mkj,mj->mk", corners[..., :2] - boxes["center"][:, None, :2],
                        np.stack([np.cos(boxes["yaw"]), np.sin(boxes["yaw"])], 1))         # M x 8
    order = np.argsort(np.where(back[:, None], local_x, -local_x), 1)[:, :4]                # the 4 nearest that end
    return np.take_along_axis(corners, order[..., None], 1)


def face_patches(image: np.ndarray, intrinsic: np.ndarray, cam2bev: np.ndarray, boxes: dict, *, crop: int,
                 max_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Patches ``[n, crop * crop * 3]`` (0..1) of the end faces one camera sees end-on, their labels ``[n]``
    (1: back), classes ``[n]`` and distances ``[n]`` (m, from the camera)."""
    origin = cam2bev[:2, 3]
    view = relative_yaw(boxes["yaw"], boxes["center"][:, :2], origin)
    dist = np.hypot(*(boxes["center"][:, :2] - origin).T)
    keep = np.flatnonzero((np.abs(np.sin(view)) <= SIDE_VIEW) & (dist < max_range)
                          & np.isin(boxes["label"], [DETECTION_CLASSES.index(c) for c in CLASSES]))
    faces = end_faces({k: v[keep] for k, v in boxes.items()}, origin)                      # n x 4 x 3
    cam = apply_transform(invert_transform(cam2bev), faces.reshape(-1, 3)).reshape(faces.shape)
    h, w = image.shape[:2]
    out = []
    for i, pts in zip(keep, cam):
        if (pts[:, 2] < 0.5).any():
            continue
        uv = pts[:, :2] / pts[:, 2:] * intrinsic[[0, 1], [0, 1]] + intrinsic[[0, 1], [2, 2]]
        (u0, v0), (u1, v1) = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
        if u1 - u0 < MIN_PIXELS or v1 - v0 < MIN_PIXELS:
            continue
        patch = cv2.resize(image[v0:v1, u0:u1], (crop, crop), interpolation=cv2.INTER_AREA)
        out.append((patch.reshape(-1) / 255.0, int(np.abs(view[i]) < np.pi / 2), boxes["label"][i], dist[i]))
    if not out:
        return np.zeros((0, crop * crop * 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    x, y, c, d = zip(*out)
    return np.stack(x), np.array(y), np.array(c), np.array(d)


def collect(reader: IngestReader, rows: np.ndarray, *, crop: int, max_range: float) -> tuple[np.ndarray, ...]:
    """Every camera of every row: patches, labels, classes, distances and scene indices (concatenated)."""
    scene = np.asarray(stores.open_store(reader.url)["samples/scene"][:])
    parts = []
    for row in rows:
        s, boxes = reader.sample(int(row)), reader.boxes(int(row), seen_only=True)
        for n, path in enumerate(s["image_path"]):
            got = face_patches(reader.image(path), s["cam_intrinsic"][n], s["cam2bev"][n], boxes, crop=crop,
                               max_range=max_range)
            parts.append((*got, np.full(len(got[1]), scene[row])))
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(5))


def balanced(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """n, accuracy, balanced accuracy (mean of the two labels' recalls) and the majority share."""
    recalls = [float((pred[y == k] == k).mean()) for k in (0, 1) if (y == k).any()]
    return {"n": int(len(y)), "accuracy": round(float((pred == y).mean()), 4),
            "balanced_accuracy": round(float(np.mean(recalls)), 4),
            "majority": round(float(max(y.mean(), 1 - y.mean())), 4)}


def scene_out(x: np.ndarray, y: np.ndarray, scene: np.ndarray, *, folds: int) -> tuple[np.ndarray, float]:
    """Out-of-fold answers ``[n]`` (-1: a fold with one label only to fit on) and the mean in-fold balanced
    accuracy, the scenes dealt into ``folds`` folds by index."""
    pred, fitted = np.full(len(y), -1), []
    fold = np.unique(scene, return_inverse=True)[1] % folds
    for k in range(folds):
        fit, out = fold != k, fold == k
        if len(np.unique(y[fit])) < 2 or not out.any():
            continue
        mean, scale, w = fit_probe(x[fit], y[fit], l2=1e-2)
        pred[out] = (((x[out] - mean) / scale) @ w[:-1] + w[-1]) > 0
        fitted.append(accuracy((mean, scale, w), x[fit], y[fit])["balanced_accuracy"])
    return pred, round(float(np.mean(fitted)), 4) if fitted else float("nan")


def probe_store(store: str, *, every: int, folds: int, crop: int, max_range: float) -> dict:
    """Per class: the pooled out-of-fold scores, in all and by band, and the mean fitted score."""
    reader = IngestReader(store)
    rows = np.flatnonzero(np.asarray(stores.open_store(store)["samples/frame"][:]) % every == 0)
    x, y, label, dist, scene = collect(reader, rows, crop=crop, max_range=max_range)
    classes = {}
    for k, name in enumerate(DETECTION_CLASSES):
        mine = np.flatnonzero(label == k)
        if name not in CLASSES or min((y[mine] == 0).sum(), (y[mine] == 1).sum()) < 8:
            classes[name] = {"n": int(len(mine))}
            continue
        pred, fitted = scene_out(x[mine], y[mine], scene[mine], folds=folds)
        ok = pred >= 0
        got = {"scene_out": balanced(pred[ok], y[mine][ok]), "fitted_balanced_accuracy": fitted}
        for lo, hi in BANDS:
            band = ok & (dist[mine] >= lo) & (dist[mine] < hi)
            if band.any():
                got[f"scene_out_{lo:.0f}_{hi:.0f}m"] = balanced(pred[band], y[mine][band])
        classes[name] = got
    return {"ingest": store, "scenes": int(len(np.unique(scene))), "keyframes": int(len(rows)), "classes": classes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ingest", nargs="+", required=True, metavar="NAME=STORE", help="one ingest store per world")
    ap.add_argument("--every", type=int, default=2, help="every k-th keyframe of each scene")
    ap.add_argument("--folds", type=int, default=4, help="scene folds")
    ap.add_argument("--crop", type=int, default=8, help="patch side (pixels)")
    ap.add_argument("--max-range", type=float, default=40.0)
    args = add_out(ap).parse_args()
    named = [a.split("=", 1) if "=" in a else (Path(a).parent.name, a) for a in args.ingest]
    emit({"crop": args.crop, "max_range_m": args.max_range, "every": args.every, "folds": args.folds,
          "worlds": {name: probe_store(store, every=args.every, folds=args.folds, crop=args.crop,
                                       max_range=args.max_range) for name, store in named}},
         args.out, precision="float32")


if __name__ == "__main__":
    main()
