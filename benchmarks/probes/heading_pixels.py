"""How much of an object's front/back shows in the pixels alone: a linear probe on small crops of its end face.

    python benchmarks/probes/heading_pixels.py --ingest world2=W2/ingest.zarr world3=W3/ingest.zarr \\
        [--train-every 2] [--max-range 40] [--out OUT.json]

No network is involved. For every annotated object of a class with a front and a back (not cones or barriers)
that has LiDAR points, lies within ``--max-range`` m and is seen end-on by a camera (its heading within 45° of
the ray: ``heading.SIDE_VIEW``), the end face towards that camera is projected into its image (the recorded
JPEG, at the recorded size) and its window resized to a ``--crop`` x ``--crop`` RGB patch; the label is which end
shows (1: its back). Per class, an L2 logistic regression on the patches of the training split's keyframes
(every ``--train-every``-th) is scored as balanced accuracy on the training rows and on the held-out split, by
distance band. Each ``NAME=STORE`` is one world (or one real dataset) and is probed on its own; the same seed's
worlds 2 and 3 hold the same boxes, so their numbers differ by appearance only (docs/experiments/heading.md).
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
from pipelines.data.splits import split_rows  # noqa: E402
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
    """Every camera of every row: patches, labels, classes, distances (concatenated)."""
    parts = []
    for row in rows:
        s, boxes = reader.sample(int(row)), reader.boxes(int(row), seen_only=True)
        for n, path in enumerate(s["image_path"]):
            parts.append(face_patches(reader.image(path), s["cam_intrinsic"][n], s["cam2bev"][n], boxes, crop=crop,
                                      max_range=max_range))
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))


def probe_store(store: str, *, train_every: int, crop: int, max_range: float) -> dict:
    """Per class: the probe's scores on the training rows and on the held-out split, in all and by band."""
    ingest, reader = stores.open_store(store), IngestReader(store)
    train = collect(reader, split_rows(ingest, None, "train")[::train_every], crop=crop, max_range=max_range)
    val = collect(reader, split_rows(ingest, None, "val"), crop=crop, max_range=max_range)
    classes = {}
    for k, name in enumerate(DETECTION_CLASSES):
        tr, va = train[2] == k, val[2] == k
        if name not in CLASSES or min((train[1][tr] == 0).sum(), (train[1][tr] == 1).sum()) < 8 or not va.any():
            classes[name] = {"train": {"n": int(tr.sum())}, "val": {"n": int(va.sum())}}
            continue
        probe = fit_probe(train[0][tr], train[1][tr], l2=1e-2)
        got = {"train": accuracy(probe, train[0][tr], train[1][tr]), "val": accuracy(probe, val[0][va], val[1][va])}
        for lo, hi in BANDS:
            band = va & (val[3] >= lo) & (val[3] < hi)
            if band.any():
                got[f"val_{lo:.0f}_{hi:.0f}m"] = accuracy(probe, val[0][band], val[1][band])
        classes[name] = got
    return {"ingest": store, "classes": classes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ingest", nargs="+", required=True, metavar="NAME=STORE", help="one ingest store per world")
    ap.add_argument("--train-every", type=int, default=2, help="fit on every k-th training keyframe")
    ap.add_argument("--crop", type=int, default=8, help="patch side (pixels)")
    ap.add_argument("--max-range", type=float, default=40.0)
    args = add_out(ap).parse_args()
    named = [a.split("=", 1) if "=" in a else (Path(a).parent.name, a) for a in args.ingest]
    emit({"crop": args.crop, "max_range_m": args.max_range, "train_every": args.train_every,
          "worlds": {name: probe_store(store, train_every=args.train_every, crop=args.crop, max_range=args.max_range)
                     for name, store in named}}, args.out, precision="float32")


if __name__ == "__main__":
    main()
