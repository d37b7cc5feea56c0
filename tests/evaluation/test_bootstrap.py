"""Scene bootstrap: resampled splits are valid metric inputs, identity draws reproduce the metric exactly, and
paired draws share their scenes."""
from __future__ import annotations

import numpy as np
import pytest
from test_metrics import perturbed, racks_on_cycles, random_gt

from pipelines.evaluation import bootstrap as B
from pipelines.evaluation import metrics as M


def _split(seed: int = 0, n_samples: int = 12):
    rng = np.random.default_rng(seed)
    gt, ego = random_gt(rng, n_samples, 10, "s", twins=False)
    racks = racks_on_cycles(rng, gt)
    scenes = np.repeat(np.arange(n_samples // 3), 3)  # 4 scenes of 3 samples
    return B.Split(gt, racks, ego, scenes), perturbed(rng, gt, keep=0.8, sigma=1.0)


def test_resample_boxes_copies_samples_in_pick_order():
    split, _ = _split()
    picks = np.array([3, 3, 0])
    r = B.resample_boxes(split.gt, picks)
    assert r.sample_tokens == ("s0003#0", "s0003#1", "s0000#2")
    n3 = int((split.gt.sample == 3).sum())
    assert r.sample.tolist() == [0] * n3 + [1] * n3 + [2] * int((split.gt.sample == 0).sum())
    np.testing.assert_array_equal(r.translation[:n3], split.gt.translation[split.gt.sample == 3])
    np.testing.assert_array_equal(r.translation[n3:2 * n3], r.translation[:n3])
    racks = B.resample_racks(split.racks, picks)
    assert len(racks) == 2 * int((split.racks.sample == 3).sum()) + int((split.racks.sample == 0).sum())


def test_identity_draw_is_the_metric_itself():
    split, pred = _split()
    full = B.scores(split, pred)
    m, _ = M.score_detections(split.gt, split.racks, pred, split.ego, M.DetectionConfig.cvpr_2019())
    assert full["mean_ap"] == m.mean_ap and full["nd_score"] == m.nd_score and 0 < m.mean_ap < 1
    assert B.scores(split, pred, np.arange(len(split.ego))) == pytest.approx(full, abs=1e-12)


def test_scene_picks_draw_whole_scenes():
    split, _ = _split()
    picks = B.scene_picks(split.scenes, np.random.default_rng(1))
    assert len(picks) == len(split.scenes)  # 4 scenes of 3 drawn
    blocks = picks.reshape(4, 3)
    assert all(b.tolist() == [3 * (b[0] // 3) + i for i in range(3)] for b in blocks)


def test_paired_draws_share_scenes_and_spread_around_the_value():
    split, pred = _split()
    draws = B.paired_bootstrap(split, {"a": pred, "b": pred}, draws=20, seed=0)
    assert all(d["a"] == d["b"] for d in draws)
    maps = np.array([d["a"]["mean_ap"] for d in draws])
    iv = B.interval(B.scores(split, pred)["mean_ap"], maps)
    assert iv.low < iv.high and maps.std() > 0
    assert iv.to_dict()["level"] == 0.9


def test_interval_is_the_central_percentiles():
    iv = B.interval(0.5, np.r_[np.arange(101.0), np.nan], level=0.8)
    assert (iv.value, iv.low, iv.high) == pytest.approx((0.5, 10.0, 90.0))
    assert np.isnan(B.interval(1.0, np.array([np.nan])).low)
