"""Phase 1 end to end on the tiny world: train --stage encoder, features (resumable), depth report.

The encoder and features are the session's shared ones (``tiny_pipeline`` in conftest.py, small_config of
tiny.toml, read-only); the learning and precision checks train on the same world with tiny.toml itself."""
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_TOML
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.config import load_config
from pipelines.core.contract import StageError, StageRun
from pipelines.core.geometry import BevGrid
from pipelines.core.precision import autocast, batchnorm_in_float32
from pipelines.data.pairs import PairDataset, collate_pairs
from pipelines.data.reader import IngestReader
from pipelines.model.encoder import STRIDE, EncoderModel, depth_loss, depth_warmup_loss, phase1_loss
from pipelines.model.splat import plan_splat, splat
from pipelines.stages.features import features as features_stage
from pipelines.stages.train import train_encoder


@pytest.fixture(scope="module")
def world(tiny_world) -> dict:
    """The shared tiny world (read-only): ``cfg`` is what the shared stages ran with, ``tiny`` tiny.toml itself."""
    return {"root": tiny_world.root, "cfg": tiny_world.cfg, "tiny": load_config(TINY_TOML),
            "ingest": tiny_world.ingest}


@pytest.fixture(scope="module")
def encoder(tiny_pipeline) -> Path:
    return tiny_pipeline.encoder


def test_encoder_checkpoint_records_its_provenance(world, encoder):
    ckpt = load_checkpoint(encoder)
    assert ckpt["stage"] == "encoder" and ckpt["complete"] is True and ckpt["step"] == world["cfg"].train_encoder.steps
    assert ckpt["upstream"]["ingest"]["fingerprint"] == stores.open_store(world["ingest"]).attrs["fingerprint"]
    assert any(k.startswith("bev_layers.") for k in ckpt["model"]) and any(k.startswith("head.") for k in ckpt["model"])
    assert (world["root"] / "encoder.pt.config.toml").is_file() and (world["root"] / "encoder.loss.png").is_file()
    with pytest.raises(StageError, match="--overwrite"):
        train_encoder(world["ingest"], encoder, world["cfg"], split=None, overwrite=False, resume=False, device="cpu",
                             run=StageRun("t", quiet=True))


def test_short_training_lowers_the_depth_loss(world, tmp_path):
    cfg = dataclasses.replace(world["cfg"], train_encoder=dataclasses.replace(
        world["cfg"].train_encoder, steps=16, lr=3e-3, log_every=1, checkpoint_every=1000))
    out = tmp_path / "longer.pt"
    train_encoder(world["ingest"], out, cfg, split=None, overwrite=False, resume=False, device="cpu",
                  run=StageRun("t", quiet=True))
    log = [json.loads(x) for x in (tmp_path / "longer.log.jsonl").read_text().splitlines()]
    depth = np.array([r["loss_depth"] for r in log])
    assert len(depth) == 16 and depth[-4:].mean() < 0.9 * depth[:4].mean()


def test_a_depth_warm_up_trains_depth_alone_first(world, tmp_path):
    cfg = dataclasses.replace(world["cfg"], train_encoder=dataclasses.replace(
        world["cfg"].train_encoder, steps=4, depth_warmup=3, log_every=1, checkpoint_every=1000))
    train_encoder(world["ingest"], tmp_path / "warm.pt", cfg, split=None, overwrite=False, resume=False,
                  device="cpu", run=StageRun("t", quiet=True))
    log = [json.loads(x) for x in (tmp_path / "warm.log.jsonl").read_text().splitlines() if "eval" not in x]
    assert [("loss_depth" in r, "loss_heatmap" in r) for r in log] == [(True, False)] * 3 + [(True, True)]
    assert load_checkpoint(tmp_path / "warm.pt")["config"]["train_encoder"]["depth_warmup"] == 3
    with pytest.raises(StageError, match="depth_warmup = 3: phase 1 runs 1 steps in all"):
        epochs = dataclasses.replace(cfg.train_encoder, epochs=1e-6)  # 1 step
        train_encoder(world["ingest"], tmp_path / "short.pt", dataclasses.replace(cfg, train_encoder=epochs),
                      split=None, overwrite=False, resume=False, device="cpu", run=StageRun("t", quiet=True))


@pytest.fixture(scope="module")
def features(tiny_pipeline) -> str:
    return tiny_pipeline.features


def test_features_store_layout(world, features):
    g = stores.open_store(features)
    cfg, n = world["cfg"], stores.open_store(world["ingest"]).attrs["num_samples"]
    h, w = cfg.data.image_size[0] // 16, cfg.data.image_size[1] // 16
    assert g.attrs["complete"] and g.attrs["stage"] == "features" and g.attrs["feature_hw"] == [h, w]
    assert g["frames/context"].shape == (n, 6, cfg.model.context_channels, h, w)
    assert g["frames/depth"].shape == (n, 6, cfg.model.depth_bins, h, w) and g["frames/depth"].dtype == np.float16
    np.testing.assert_allclose(np.asarray(g["frames/depth"][0], np.float32).sum(1), 1.0, atol=2e-2)
    assert stores.rows_done(g).all()
    assert g.attrs["upstream"]["encoder"]["fingerprint"] == load_checkpoint(Path(world["root"] / "encoder.pt"))[
        "fingerprint"]


def test_features_resume_equals_an_uninterrupted_run(world, encoder, features, monkeypatch, tmp_path):
    import pipelines.stages.features as feat

    calls = {"n": 0}
    real = feat.encode_frame

    def dies_at_5(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*a, **k)

    out = str(tmp_path / "features-resumed.zarr")
    monkeypatch.setattr(feat, "encode_frame", dies_at_5)
    with pytest.raises(KeyboardInterrupt):
        features_stage(world["ingest"], encoder, out, report=False, overwrite=False, resume=False, device="cpu",
                   run=StageRun("f", quiet=True))
    monkeypatch.setattr(feat, "encode_frame", real)
    assert stores.state(out) is False and stores.rows_done(stores.open_store(out)).sum() == 4
    with pytest.raises(StageError, match="--resume"):
        features_stage(world["ingest"], encoder, out, report=False, overwrite=False, resume=False, device="cpu",
                   run=StageRun("f", quiet=True))
    features_stage(world["ingest"], encoder, out, report=False, overwrite=False, resume=True, device="cpu",
                   run=StageRun("f", quiet=True))
    a, b = stores.open_store(features), stores.open_store(out)
    for key in ("frames/context", "frames/depth", "frames/ida"):
        np.testing.assert_array_equal(np.asarray(a[key][:]), np.asarray(b[key][:]))


def test_depth_report_has_every_band(world, encoder, features, tmp_path):
    copy = str(tmp_path / "features.zarr")  # the report is written beside the store: a copy of the shared one
    shutil.copytree(features, copy)
    features_stage(world["ingest"], encoder, copy, report=True, overwrite=False, resume=False, device="cpu",
                   run=StageRun("f", quiet=True))
    report = json.loads(Path(copy + ".depth-report.json").read_text())
    assert set(report) == {"mono", "mono+stereo"}
    for bands in report.values():
        assert set(bands) == {"0-20 m", "20-40 m", "40-58 m", "all"}
        assert bands["all"]["points"] > 0 and 0 < bands["all"]["abs_rel"] < 10


def test_features_refuses_a_non_encoder_checkpoint(world, tmp_path):
    from pipelines.core.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "head.pt", {"stage": "head", "complete": True})
    with pytest.raises(StageError, match="expected 'encoder'"):
        features_stage(world["ingest"], tmp_path / "head.pt", str(tmp_path / "f.zarr"), report=False, overwrite=False,
                       resume=False, device="cpu", run=StageRun("f", quiet=True))


def test_features_cli_with_profile_trace(world, encoder, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "features-cli.zarr"
    proc = subprocess.run([sys.executable, "-m", "sfcli", "features", "--ingest", world["ingest"], "--encoder",
                           str(encoder), "--out", str(out), "--device", "cpu", "--profile", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert stores.state(str(out)) is True
    trace = json.loads(Path(str(out) + ".trace.json").read_text())
    assert trace["traceEvents"]


def _loss_and_grads(model, batch, precision: str) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    """The phase-1 loss of one batch (total and parts) and every parameter's gradient under ``precision``."""
    model.zero_grad(set_to_none=True)
    with autocast(precision, torch.device("cpu")):
        loss, parts = phase1_loss(model, batch)
    loss.backward()
    losses = {"total": float(loss.detach()), **parts}
    return losses, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _cosine(a: dict, b: dict, prefix: str) -> float:
    x = torch.cat([a[n].flatten() for n in b if n.startswith(prefix)])
    y = torch.cat([b[n].flatten() for n in b if n.startswith(prefix)])
    return float(x @ y / (x.norm() * y.norm()))


def test_a_bfloat16_step_matches_float32(world):
    """bf16 autocast against fp32 on one batch of the untrained tiny model: the depth loss within 0.5 % (measured
    0.08 %), the whole loss within 12 % (measured 7.2 %: the focal heatmap loss of an untrained head sums ~10^4
    cells at p ~ 0.1 and moves 2-8 % between draws of the initial weights, with or without stereo), the head's
    gradient at cosine >= 0.95 (measured 0.988 on 2 threads, 0.969 on 1: the reduction order moves it). Gradients
    further back are not comparable at initialisation: the untrained net is ill-conditioned (fp32 and fp64
    gradients already differ by 0.36 %, a condition number near 4e4), so bf16's 0.4 % rounding leaves them at
    cosine 0.1-0.4 (measured; training still learns, see docs/experiments/demo.md's curves). What stays fp32 is
    checked exactly: parameters, gradients, batch-norm statistics, and the splat, stereo correlation and losses,
    which run with autocast off."""
    cfg = world["tiny"]
    ds = PairDataset(IngestReader(world["ingest"]), np.arange(2), cfg.data, STRIDE, train=True, seed=0)
    batch = collate_pairs([ds[(0, 0)], ds[(1, 0)]])
    torch.manual_seed(0)
    model = batchnorm_in_float32(EncoderModel(cfg).train())
    state = {k: v.clone() for k, v in model.state_dict().items()}
    loss32, g32 = _loss_and_grads(model, batch, "float32")
    model.load_state_dict(state)
    loss16, g16 = _loss_and_grads(model, batch, "bfloat16")
    assert abs(loss16["loss_depth"] - loss32["loss_depth"]) <= 0.005 * loss32["loss_depth"], (loss16, loss32)
    assert abs(loss16["total"] - loss32["total"]) <= 0.12 * loss32["total"], (loss16, loss32)
    assert _cosine(g16, g32, "head.") >= 0.95
    assert all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in g16.values())
    bn = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn and all(m.running_mean.dtype == m.running_var.dtype == torch.float32 for m in bn)


def test_accumulating_ops_run_in_float32_under_autocast():
    torch.manual_seed(0)
    probs, ctx = torch.rand(1, 1, 3, 2, 2).softmax(2), torch.randn(1, 1, 4, 2, 2)
    k = torch.tensor([[[[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]]]])
    plan = plan_splat(torch.eye(4)[None, None], k, torch.eye(3)[None, None], image_size=(4, 4), feat_size=(2, 2),
                      depths=torch.tensor([2.0, 3.0, 4.0]), grid=BevGrid(-8, 8, -8, 8, 1.0), z_range=(-5.0, 5.0))
    with autocast("bfloat16", torch.device("cpu")):
        assert torch.nn.functional.linear(ctx[..., 0, 0], torch.randn(4, 4)).dtype == torch.bfloat16
        out = splat(probs.bfloat16(), ctx.bfloat16(), plan)
        d = depth_loss(torch.randn(1, 1, 112, 2, 2).bfloat16(), torch.full((1, 1, 2, 2), 10.0), (2.0, 58.0, 0.5))
        assert out.dtype == d.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), splat(probs.bfloat16().float(), ctx.bfloat16().float(), plan).numpy(),
                               rtol=1e-6, atol=1e-7)


def _encoder_at(encoder: Path, precision: str, out: Path) -> Path:
    """A copy of the encoder checkpoint whose phase 1 says it trained in ``precision``."""
    from pipelines.core.checkpoint import save_checkpoint

    ckpt = load_checkpoint(encoder)
    ckpt["config"]["train_encoder"]["precision"] = precision
    save_checkpoint(out, ckpt)
    return out


def test_features_run_at_the_training_precision_within_the_stated_tolerance(world, encoder, tmp_path):
    from pipelines.stages.features import BF16_TOLERANCE, reopen_features_store

    stored = {}
    for precision in ("float32", "bfloat16"):
        out = str(tmp_path / f"features-{precision}.zarr")
        features_stage(world["ingest"], _encoder_at(encoder, precision, tmp_path / f"{precision}.pt"), out,
                       report=False, overwrite=False, resume=False, device="cpu", run=StageRun("f", quiet=True))
        g = stores.open_store(out)
        assert g.attrs["precision"] == precision
        stored[precision] = {k: np.asarray(g[f"frames/{k}"][:], np.float32) for k in ("context", "depth")}
    a, b = stored["float32"], stored["bfloat16"]
    assert not np.array_equal(a["context"], b["context"])  # bfloat16 did run
    assert np.abs(a["depth"] - b["depth"]).max() <= BF16_TOLERANCE["depth_abs"]
    rel = np.sqrt(np.mean((a["context"] - b["context"]) ** 2) / np.mean(a["context"] ** 2))
    assert rel <= BF16_TOLERANCE["context_rel_rms"]
    ingest_prov = stores.provenance(stores.open_store(world["ingest"]))
    with pytest.raises(StageError, match="another precision"):  # a resume (or a shard) may not mix the two
        reopen_features_store(str(tmp_path / "features-bfloat16.zarr"), load_checkpoint(encoder), ingest_prov,
                              precision="float32")


def test_the_depth_warm_up_loss_is_the_depth_term_and_trains_the_encoder_alone(world):
    cfg = world["tiny"]
    ds = PairDataset(IngestReader(world["ingest"]), np.arange(2), cfg.data, STRIDE, train=True, seed=0)
    batch = collate_pairs([ds[(0, 0)], ds[(1, 0)]])
    torch.manual_seed(0)
    model = EncoderModel(cfg).eval()  # eval: batch norm from its running statistics, so both passes see the same
    loss, parts = depth_warmup_loss(model, batch)
    _, full_parts = phase1_loss(model, batch)
    assert parts == {"loss_depth": pytest.approx(full_parts["loss_depth"], rel=1e-6)}
    assert float(loss.detach()) == pytest.approx(cfg.train_encoder.depth_weight * parts["loss_depth"], rel=1e-6)
    model.zero_grad(set_to_none=True)
    loss.backward()
    trained = {n.split(".")[0] for n, p in model.named_parameters() if p.grad is not None}
    assert trained == {"encoder"}  # the per-frame BEV layers, BEV encoder and head are not run
    assert any(p.grad is not None for n, p in model.named_parameters() if n.startswith("encoder.stereo"))
