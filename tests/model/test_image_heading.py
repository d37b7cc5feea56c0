"""The image-space heading target and loss (pipelines/model/image_heading.py): a per-cell loop, and phase 1."""
import dataclasses

import numpy as np
import pytest
import torch

from pipelines.core.geometry import BOX_EDGES, box_corners, clip_to_near
from pipelines.core.vocabulary import CLASS_INDEX
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.reader import IngestReader
from pipelines.model.encoder import STRIDE, EncoderModel, phase1_loss
from pipelines.model.image_heading import MIN_DEPTH, NO_FRONT, image_heading_loss, image_heading_targets


# ----------------------------------------------------------------------------- the naive oracle
def _clipped_points(cam: np.ndarray) -> list[np.ndarray]:
    """Corners ``8 x 3`` (camera frame) at least MIN_DEPTH ahead, and each edge's crossing of that plane."""
    pts = [c for c in cam if c[2] >= MIN_DEPTH]
    for i, j in BOX_EDGES.tolist():
        a, b = cam[i], cam[j]
        if (a[2] - MIN_DEPTH) * (b[2] - MIN_DEPTH) < 0:
            pts.append(a + (MIN_DEPTH - a[2]) / (b[2] - a[2]) * (b - a))
    return pts


def _outline(box: dict, k: int, cam2bev: np.ndarray, proj: np.ndarray):
    """(u0, v0, u1, v1) of box ``k`` in one camera and its centre's distance, or None where none of it is ahead."""
    corners = box_corners(box["center"][k], box["size"][k], np.float64(box["yaw"][k]))
    bev2cam = np.linalg.inv(cam2bev)  # the BEV augmentation scales: not a rigid transform
    cam = corners @ bev2cam[:3, :3].T + bev2cam[:3, 3]
    pts = _clipped_points(cam)
    if not pts:
        return None
    uv = np.array([(proj @ p)[:2] / max((proj @ p)[2], MIN_DEPTH) for p in pts])
    return (*uv.min(0), *uv.max(0)), float(np.linalg.norm(cam.mean(0)))


def oracle(boxes, cam2bev, intrinsics, ida, feat_hw):
    """One cell at a time: the nearest covering box's (sin, cos) of its yaw relative to the camera's ray, the sine
    mirrored where the image or the BEV frame is flipped (not both)."""
    b, n = cam2bev.shape[:2]
    target, mask = np.zeros((b, n, 2) + feat_hw), np.zeros((b, n) + feat_hw, dtype=bool)
    for s in range(b):
        for c in range(n):
            c2b, ia = cam2bev[s, c].double().numpy(), ida[s, c].double().numpy()
            proj = ia @ intrinsics[s, c].double().numpy()
            seen = [(k, _outline(boxes[s], k, c2b, proj)) for k in range(len(boxes[s]["yaw"]))
                    if int(boxes[s]["label"][k]) not in NO_FRONT]
            seen = [(k, o) for k, o in seen if o is not None]
            for r in range(feat_hw[0]):
                for col in range(feat_hw[1]):
                    u, v = col * STRIDE + (STRIDE - 1) / 2, r * STRIDE + (STRIDE - 1) / 2
                    hits = [(dist, k) for k, ((u0, v0, u1, v1), dist) in seen if u0 <= u <= u1 and v0 <= v <= v1]
                    if not hits:
                        continue
                    k = min(hits)[1]
                    x, y = boxes[s]["center"][k][:2] - c2b[:2, 3]
                    rel = float(boxes[s]["yaw"][k]) - np.arctan2(y, x)
                    flip = -1.0 if (np.linalg.det(ia[:2, :2]) < 0) != (np.linalg.det(c2b[:3, :3]) < 0) else 1.0
                    target[s, c, :, r, col] = flip * np.sin(rel), np.cos(rel)
                    mask[s, c, r, col] = True
    return target, mask


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tiny(tiny_world):
    return tiny_world.cfg


@pytest.fixture(scope="module")
def batch(tiny_world, tiny):
    """Two augmented training samples of the tiny world (image flips, rotations, BEV augmentation)."""
    ds = PairDataset(IngestReader(tiny_world.ingest), np.arange(4), tiny.data, STRIDE, train=True, seed=3)
    return collate_pairs([ds[(0, 0)], ds[(3, 0)]])


def _feat_hw(cfg) -> tuple[int, int]:
    return cfg.data.image_size[0] // STRIDE, cfg.data.image_size[1] // STRIDE


def _crowded(batch, seed: int = 0) -> list[dict]:
    """The batch's boxes plus random ones around the ego (some straddling a camera's near plane)."""
    rng = np.random.default_rng(seed)
    out = []
    for box in batch["boxes"]:
        k = 30
        extra = {"center": np.c_[rng.uniform(-12, 12, (k, 2)), rng.uniform(0, 2, k)],
                 "size": rng.uniform(0.5, 6, (k, 3)), "yaw": rng.uniform(-np.pi, np.pi, k),
                 "velocity": np.zeros((k, 2)), "label": rng.integers(0, 10, k)}
        out.append({f: np.concatenate([np.asarray(box[f], dtype=np.float64), extra[f]]) for f in extra})
    return out


# ----------------------------------------------------------------------------- tests
def test_the_near_plane_clip_keeps_the_oracles_points():
    """core.geometry.clip_to_near (the renderer's, which the targets use): the corners ahead and the crossings."""
    rng = np.random.default_rng(1)
    corners = box_corners(rng.normal(size=(5, 3)), rng.uniform(0.5, 4, (5, 3)), rng.uniform(-3, 3, 5))  # z ~ 0
    points, ok = clip_to_near(corners, MIN_DEPTH)
    for k in range(5):
        got, want = points[k][ok[k]], np.array(_clipped_points(corners[k]))
        np.testing.assert_allclose(got[np.lexsort(got.T)], want[np.lexsort(want.T)], atol=1e-12)


@pytest.mark.parametrize("crowded", [False, True])
def test_targets_match_the_per_cell_oracle(batch, tiny, crowded):
    boxes = _crowded(batch) if crowded else batch["boxes"]
    args = (boxes, batch["cam2bev"], batch["intrinsics"], batch["ida"])
    target, mask = image_heading_targets(*args, feat_hw=_feat_hw(tiny), stride=STRIDE)
    want_t, want_m = oracle(*args, _feat_hw(tiny))
    assert mask.dtype == torch.bool and mask.shape == want_m.shape and target.shape == want_t.shape
    np.testing.assert_array_equal(mask.numpy(), want_m)
    np.testing.assert_allclose(target.numpy(), want_t, atol=1e-5)
    assert want_m.any() and (not crowded or want_m.mean() > 0.3)
    assert (target.numpy()[~np.broadcast_to(mask.numpy()[:, :, None], target.shape)] == 0).all()


def test_a_flipped_image_mirrors_the_sine_and_keeps_the_cosine(batch, tiny):
    boxes = _crowded(batch, seed=2)
    flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    flip[0, 2] = tiny.data.image_size[1] - 1  # the mirror of the network image onto itself
    ida = flip @ batch["ida"]
    plain, m0 = image_heading_targets(boxes, batch["cam2bev"], batch["intrinsics"], batch["ida"],
                                      feat_hw=_feat_hw(tiny), stride=STRIDE)
    mirrored, m1 = image_heading_targets(boxes, batch["cam2bev"], batch["intrinsics"], ida,
                                         feat_hw=_feat_hw(tiny), stride=STRIDE)
    np.testing.assert_array_equal(m1.numpy(), m0.flip(-1).numpy())  # the outline mirrors too
    np.testing.assert_allclose(mirrored.numpy(), (plain * torch.tensor([-1.0, 1.0])[:, None, None]).flip(-1).numpy(),
                               atol=1e-5)


def test_the_targets_do_not_depend_on_the_bev_frame(batch, tiny):
    """The same scene in a flipped, turned and scaled BEV frame (boxes and cameras alike) has the same targets."""
    boxes = _crowded(batch, seed=4)
    turn, scale = 0.3, 1.04
    bda = np.diag([scale, -scale, scale, 1.0]) @ np.array(
        [[np.cos(turn), -np.sin(turn), 0, 0], [np.sin(turn), np.cos(turn), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    moved = [{**b, "center": b["center"] @ bda[:3, :3].T, "size": b["size"] * scale, "yaw": -(b["yaw"] + turn)}
             for b in boxes]
    cam2bev = torch.as_tensor(bda) @ batch["cam2bev"].double()
    args = {"feat_hw": _feat_hw(tiny), "stride": STRIDE}
    t0, m0 = image_heading_targets(boxes, batch["cam2bev"], batch["intrinsics"], batch["ida"], **args)
    t1, m1 = image_heading_targets(moved, cam2bev, batch["intrinsics"], batch["ida"], **args)
    assert m0.any()
    np.testing.assert_array_equal(m1.numpy(), m0.numpy())
    np.testing.assert_allclose(t1.numpy(), t0.numpy(), atol=1e-5)


def test_objects_without_a_front_give_no_target(batch, tiny):
    boxes = [dict(b, label=np.full(len(b["yaw"]), CLASS_INDEX["barrier"])) for b in _crowded(batch)]
    _, mask = image_heading_targets(boxes, batch["cam2bev"], batch["intrinsics"], batch["ida"],
                                    feat_hw=_feat_hw(tiny), stride=STRIDE)
    assert not mask.any()
    empty = [{k: v[:0] for k, v in b.items()} for b in boxes]
    target, mask = image_heading_targets(empty, batch["cam2bev"], batch["intrinsics"], batch["ida"],
                                         feat_hw=_feat_hw(tiny), stride=STRIDE)
    assert not mask.any() and target.shape[:3] == (2, batch["cam2bev"].shape[1], 2)


def test_the_loss_is_the_masked_l1_mean():
    torch.manual_seed(0)
    pred = torch.randn(2, 3, 2, 4, 5, requires_grad=True)
    target, mask = torch.randn(2, 3, 2, 4, 5), torch.rand(2, 3, 4, 5) > 0.6
    loss = image_heading_loss(pred, target, mask)
    want = (pred - target).abs().sum(2)[mask].mean()
    assert float(loss.detach()) == pytest.approx(float(want.detach()), rel=1e-6)
    loss.backward()
    assert (pred.grad.abs().sum(2)[~mask] == 0).all() and (pred.grad.abs().sum(2)[mask] > 0).all()
    assert float(image_heading_loss(pred, target, torch.zeros_like(mask)).detach()) == 0.0


def test_phase1_adds_the_loss_and_trains_the_readout_and_context(batch, tiny):
    cfg = dataclasses.replace(tiny, train_encoder=dataclasses.replace(tiny.train_encoder, image_heading_weight=0.5))
    torch.manual_seed(0)
    model = EncoderModel(cfg).eval()
    loss, parts = phase1_loss(model, batch)
    assert parts["loss_image_heading"] > 0
    torch.manual_seed(0)
    plain = EncoderModel(tiny).eval()
    assert not hasattr(plain, "image_heading")  # off: no parameters, the counts of tests/model/test_param_counts.py
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("image_heading.")})
    base, base_parts = phase1_loss(plain, batch)
    assert float(loss.detach()) == pytest.approx(float(base.detach()) + 0.5 * parts["loss_image_heading"], rel=1e-5)
    model.zero_grad(set_to_none=True)
    (loss - base.detach()).backward()
    assert model.image_heading.conv.weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in model.named_parameters()
               if n.startswith("encoder.depthnet.context_out"))

