"""Scale-out: torchrun DDP training equals one process on the union batch; shards of a data stage equal one run.

The tiny ranks has 3 training scenes, so two ranks each hold whole scenes. Ranks run on CPU with gloo.
"""
import copy
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, TINY_TOML, assert_same_stores, small_config
from pipelines.core import distributed, stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.config import config_to_toml, load_config
from pipelines.core.contract import StageRun
from pipelines.core.distributed import Ranks, SyncBatchNorm, scene_partition, sync_batchnorm
from pipelines.data.splits import split_rows
from pipelines.stages.costvolume import costvolume
from pipelines.stages.features import features
from pipelines.stages.ingest import ingest
from pipelines.stages.synth import synth
from pipelines.stages.train import _with_model_of, train_encoder, train_plan

Q = dict(quiet=True)
B = 2  # batch per rank


def ranks_config(base, steps: int):
    """small_config of tiny.toml with 4 scenes (1 val) of 3 frames and ``steps`` float64 steps of B in both phases."""
    cfg = small_config(base)
    return dataclasses.replace(
        cfg, synth=dataclasses.replace(cfg.synth, scenes=4, keyframes=3),
        train_encoder=dataclasses.replace(cfg.train_encoder, steps=steps, batch_size=B, checkpoint_every=100,
                                          precision="float64"),
        train_fusion=dataclasses.replace(cfg.train_fusion, steps=steps, batch_size=B, checkpoint_every=100,
                                         precision="float64"))


def run_cli(*args: str, ranks: int = 1, env: dict | None = None) -> subprocess.CompletedProcess:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}",
                "-m", "sfcli"] if ranks > 1 else [sys.executable, "-m", "sfcli"]
    proc = subprocess.run([*launcher, *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module", autouse=True)
def launcher_temp(tmp_path_factory):
    """The processes this module starts keep their temporary files (torchrun's ``torchelastic_*`` log folders)
    under pytest's temporary directory, which pytest prunes, not in the system's."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TMPDIR", str(tmp_path_factory.mktemp("launcher-tmp")))
        yield


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """This module's in-process runs use one thread, as every process run_cli starts does (OMP_NUM_THREADS=1):
    another thread count splits the convolutions' sums otherwise and may change a last bit."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# Not the shared tiny world: DDP needs 3 training scenes (two ranks of whole scenes) and float64 for exact equality.
@pytest.fixture(scope="module")
def w(tmp_path_factory) -> dict:
    """synth -> ingest -> encoder -> features -> costvolume (T=1), all in one process."""
    cfg = ranks_config(load_config(TINY_TOML), steps=2)
    root = tmp_path_factory.mktemp("distributed")
    p = {"root": root, "cfg": cfg, "config": root / "small.toml", "ingest": str(root / "ingest.zarr"),
         "encoder": root / "encoder.pt", "features": str(root / "features.zarr"), "cv": str(root / "cv.zarr")}
    p["config"].write_text(config_to_toml(cfg))
    p["one_step"] = root / "one-step.toml"
    p["one_step"].write_text(config_to_toml(ranks_config(load_config(TINY_TOML), steps=1)))
    synth(root / "data", cfg, preview=False, overwrite=False, resume=False, run=StageRun("synth", **Q))
    ingest(root / "data", version=None, split=None, out=p["ingest"], cfg=cfg, overwrite=False, resume=False,
           run=StageRun("ingest", **Q))
    train_encoder(p["ingest"], p["encoder"], cfg, split=None, overwrite=False, resume=False, device="cpu",
                  run=StageRun("t", **Q))
    features(p["ingest"], p["encoder"], p["features"], report=False, overwrite=False, resume=False, device="cpu",
             run=StageRun("f", **Q))
    costvolume(p["features"], p["ingest"], p["encoder"], 1, p["cv"], overwrite=False, resume=False, device="cpu",
               run=StageRun("c", **Q))
    return p


# ----------------------------------------------------------------------------- pieces
def test_scene_partition_keeps_scenes_whole_and_balances():
    scenes = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])
    parts = scene_partition(scenes, 2)
    assert [p.tolist() for p in parts] == [[5, 6, 7, 8, 9], [0, 1, 2, 3, 4]]
    for p in parts:
        for s in np.unique(scenes[p]):
            assert set(np.flatnonzero(scenes == s)) <= set(p.tolist())
    assert [p.tolist() for p in scene_partition(scenes, 1)] == [list(range(10))]
    assert sorted(np.concatenate(scene_partition(scenes, 3)).tolist()) == list(range(10))


def test_parse_shard_and_world_errors(monkeypatch):
    assert distributed.parse_shard("1/4") == (1, 4)
    assert distributed.parse_shard(None) is None
    for bad in ("4/4", "x", "1/0", "-1/2"):
        with pytest.raises(distributed.StageError):
            distributed.parse_shard(bad)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(distributed.StageError):
        distributed.ranks_from_env()


def test_sync_batchnorm_in_one_process_is_batchnorm_forward_and_backward():
    torch.manual_seed(0)
    bn = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4)).train()
    with torch.no_grad():
        bn[1].weight.uniform_(0.5, 1.5)
        bn[1].bias.uniform_(-1, 1)
    sync = sync_batchnorm(copy.deepcopy(bn))
    assert type(sync[1]) is SyncBatchNorm and sync.state_dict().keys() == bn.state_dict().keys()
    x = torch.randn(3, 3, 5, 6)
    a, b = bn(x), sync(x)
    assert torch.equal(a, b)  # one process: the BatchNorm2d path itself
    a.square().sum().backward()
    b.square().sum().backward()
    assert torch.equal(bn[1].weight.grad, sync[1].weight.grad)
    assert torch.equal(bn[1].running_var, sync[1].running_var)


SYNC_BN_RANK = """
import sys, torch
from pipelines.core.distributed import SyncBatchNorm
torch.distributed.init_process_group("gloo")
rank = torch.distributed.get_rank()
x = torch.load(sys.argv[1])
layer = SyncBatchNorm(4).train()
with torch.no_grad():
    layer.weight.copy_(torch.linspace(0.5, 1.5, 4))
    layer.bias.copy_(torch.linspace(-1, 1, 4))
xr = x[rank * 2:(rank + 1) * 2].clone().requires_grad_(True)
y = layer(xr)
(y * torch.arange(y.numel()).reshape(y.shape).float().sin()).sum().backward()
for p in (layer.weight, layer.bias):
    torch.distributed.all_reduce(p.grad)
torch.save({"y": y.detach(), "gx": xr.grad, "gw": layer.weight.grad, "gb": layer.bias.grad,
            "rm": layer.running_mean, "rv": layer.running_var}, sys.argv[2] + str(rank))
torch.distributed.destroy_process_group()
"""


def test_sync_batchnorm_over_two_ranks_equals_batchnorm_on_the_whole_batch(tmp_path):
    """Naive oracle: BatchNorm2d on the concatenated batch, forward, backward and running statistics."""
    torch.manual_seed(1)
    x = torch.randn(4, 4, 3, 5) * 3 + 1
    torch.save(x, tmp_path / "x.pt")
    (tmp_path / "rank.py").write_text(SYNC_BN_RANK)
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                           str(tmp_path / "rank.py"), str(tmp_path / "x.pt"), str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = [torch.load(tmp_path / f"out{r}") for r in (0, 1)]
    ref = torch.nn.BatchNorm2d(4).train()
    with torch.no_grad():
        ref.weight.copy_(torch.linspace(0.5, 1.5, 4))
        ref.bias.copy_(torch.linspace(-1, 1, 4))
    xa = x.clone().requires_grad_(True)
    y = ref(xa)
    halves = [y[r * 2:(r + 1) * 2] for r in (0, 1)]
    sum((h * torch.arange(h.numel()).reshape(h.shape).float().sin()).sum() for h in halves).backward()
    close = dict(atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.cat([o["y"] for o in out]), y.detach(), **close)
    torch.testing.assert_close(torch.cat([o["gx"] for o in out]), xa.grad, **close)
    torch.testing.assert_close(out[0]["gw"], ref.weight.grad, **close)
    torch.testing.assert_close(out[1]["gb"], ref.bias.grad, **close)
    torch.testing.assert_close(out[1]["rm"], ref.running_mean, **close)
    torch.testing.assert_close(out[1]["rv"], ref.running_var, **close)


# ----------------------------------------------------------------------------- torchrun training
def reference_steps(model, dataset, collate, loss_fn, plan, scenes: np.ndarray, steps: int) -> list[float]:
    """``steps`` steps of one process on the union of the two ranks' batches (rank 0's then rank 1's); the losses."""
    from pipelines.core.precision import DTYPES, cast_batch, default_dtype
    from pipelines.core.trainer import _Batches, make_optimizer, rank_items, train_step

    torch.manual_seed(plan.seed)
    per_rank = [iter(_Batches(plan, rank_items(len(dataset), scenes, Ranks(r, 2), plan.batch_size), 0))
                for r in (0, 1)]
    dtype = DTYPES[plan.precision]
    model.to(dtype).train()
    opt = make_optimizer(model, plan)
    losses = []
    for _ in range(steps):
        union = next(per_rank[0]) + next(per_rank[1])
        assert len(union) == 2 * plan.batch_size
        batch = cast_batch(collate([dataset[k] for k in union]), torch.device("cpu"), dtype)
        with default_dtype(dtype):
            losses.append(train_step(model, opt, batch, loss_fn, plan)[1]["loss"])
    return losses


def logged_losses(checkpoint: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in checkpoint.with_name(checkpoint.stem + ".log.jsonl").read_text()
            .splitlines()]


def assert_state_close(got: dict, want: dict) -> None:
    """Every tensor within 5e-5 (absolute, 1/40 of the tiny config's lr 2e-3); integer ones (step counters) equal.

    Compared after one step: Adam's first step moves every weight by ~lr x g / (|g| + 1e-8), so a wrong gradient
    moves it by ~lr, while the last-bit differences of near-zero gradients (the stereo neck's weights on ReLU-dead
    stride-32 channels: 1.1e-5 measured) stay far below; later steps are compared by their losses instead."""
    assert got.keys() == want.keys()
    far = {k: float((got[k].double() - want[k].double()).abs().max()) for k in want if want[k].numel()}
    bad = {k: d for k, d in far.items() if d > 5e-5}
    assert not bad, f"{len(bad)} of {len(far)} tensors differ by more than 5e-5: {dict(list(bad.items())[:5])}"


def encoder_reference(w, steps: int, *, depth_warmup: int = 0, cfg=None) -> tuple[torch.nn.Module, list[float]]:
    from pipelines.data.pairs import PairDataset, collate_pairs
    from pipelines.data.reader import IngestReader
    from pipelines.model.encoder import STRIDE, EncoderModel, depth_warmup_loss, phase1_loss

    cfg, calls = cfg or w["cfg"], []

    def loss_fn(model, batch):  # the trainer's switch, by call count (one call a step)
        calls.append(1)
        return (depth_warmup_loss if len(calls) <= depth_warmup else phase1_loss)(model, batch)

    reader = IngestReader(w["ingest"])
    rows = split_rows(stores.open_store(w["ingest"]), None, "train")
    torch.manual_seed(cfg.train_encoder.seed)
    model = EncoderModel(cfg)
    ds = PairDataset(reader, rows, cfg.data, STRIDE, train=True, seed=cfg.train_encoder.seed)
    plan = dataclasses.replace(train_plan(cfg.train_encoder), steps=steps)
    return model, reference_steps(model, ds, collate_pairs, loss_fn, plan, reader.column("scene")[rows], steps)


def test_torchrun_encoder_two_ranks_equals_one_process_on_twice_the_batch(w):
    out = w["root"] / "encoder-ddp.pt"
    proc = run_cli("train", "--stage", "encoder", "--ingest", w["ingest"], "--out", str(out), "--config",
                   str(w["one_step"]), "--device", "cpu", ranks=2)
    assert "2 ranks x 2" in proc.stderr
    ckpt = load_checkpoint(out)
    assert ckpt["complete"] and ckpt["step"] == 1
    model, losses = encoder_reference(w, steps=1)
    assert_state_close(ckpt["model"], model.state_dict())
    np.testing.assert_allclose(logged_losses(out), losses, rtol=1e-9)  # rank 0 writes the mean over ranks


def test_torchrun_encoder_later_steps_have_the_losses_of_one_process(w):
    out = w["root"] / "encoder-ddp-2.pt"
    run_cli("train", "--stage", "encoder", "--ingest", w["ingest"], "--out", str(out), "--config", str(w["config"]),
            "--device", "cpu", ranks=2)
    _, losses = encoder_reference(w, steps=2)
    assert len(logged_losses(out)) == 2  # rank 0 alone writes the log
    np.testing.assert_allclose(logged_losses(out), losses, rtol=1e-7)


def test_torchrun_encoder_with_a_depth_warm_up_is_one_process(w):
    """The warm-up step leaves the BEV networks and head without gradients: DDP must expect it (the run would stop
    otherwise), and the detection step after it has one process's loss."""
    t = dataclasses.replace(w["cfg"].train_encoder, depth_warmup=1)
    cfg = dataclasses.replace(w["cfg"], train_encoder=t)
    config, out = w["root"] / "warm.toml", w["root"] / "encoder-ddp-warm.pt"
    config.write_text(config_to_toml(cfg))
    run_cli("train", "--stage", "encoder", "--ingest", w["ingest"], "--out", str(out), "--config", str(config),
            "--device", "cpu", ranks=2)
    _, losses = encoder_reference(w, steps=2, depth_warmup=1, cfg=cfg)
    np.testing.assert_allclose(logged_losses(out), losses, rtol=1e-7)


def test_torchrun_head_two_ranks_equals_one_process_on_twice_the_batch(w):
    from pipelines.data.history_store import VolumeDataset, collate_volumes
    from pipelines.model.fusion import FusionDetector, phase2_loss

    out = w["root"] / "head-ddp.pt"
    run_cli("train", "--costvolume", w["cv"], "--ingest", w["ingest"], "--out", str(out), "--config",
            str(w["one_step"]), "--device", "cpu", ranks=2)
    ckpt = load_checkpoint(out)
    cfg = _with_model_of(w["cfg"], stores.open_store(w["cv"]))
    ing = stores.open_store(w["ingest"])
    rows = split_rows(ing, None, "train")
    torch.manual_seed(cfg.train_fusion.seed)
    model = FusionDetector(cfg, 1)
    ds = VolumeDataset(w["cv"], w["ingest"], rows, cfg, train=True, seed=cfg.train_fusion.seed)
    losses = reference_steps(model, ds, collate_volumes, phase2_loss,
                             dataclasses.replace(train_plan(cfg.train_fusion), steps=1),
                             np.asarray(ing["samples/scene"][:])[rows], steps=1)
    assert_state_close(ckpt["model"], model.state_dict())
    np.testing.assert_allclose(logged_losses(out), losses, rtol=1e-9)


def test_torchrun_end_to_end_two_ranks_equals_one_process_on_twice_the_batch(w):
    """The end-to-end phase 2 (the image side trained on, its history from the store) under torchrun: rank 0's
    checkpoint and logged loss are one process's on the union batch."""
    from pipelines.data.end_to_end import EndToEndDataset
    from pipelines.data.pairs import collate_pairs
    from pipelines.data.reader import IngestReader
    from pipelines.model.checkpoints import trained_weights
    from pipelines.model.encoder import STRIDE
    from pipelines.model.end_to_end import EndToEndDetector, end_to_end_loss
    from pipelines.model.fusion import init_from

    out = w["root"] / "e2e-ddp.pt"
    run_cli("train", "--costvolume", w["cv"], "--ingest", w["ingest"], "--init", str(w["encoder"]), "--out",
            str(out), "--config", str(w["one_step"]), "--set", "train_fusion.encoder=trained", "--device", "cpu",
            ranks=2)
    ckpt = load_checkpoint(out)
    cfg = _with_model_of(w["cfg"], stores.open_store(w["cv"]))
    cfg = dataclasses.replace(cfg, train_fusion=dataclasses.replace(cfg.train_fusion, encoder="trained"))
    ing = stores.open_store(w["ingest"])
    rows = split_rows(ing, None, "train")
    torch.manual_seed(cfg.train_fusion.seed)
    model = EndToEndDetector(cfg, 1)
    init_from(model, trained_weights(load_checkpoint(w["encoder"])))
    ds = EndToEndDataset(w["cv"], IngestReader(w["ingest"]), rows, cfg, STRIDE, train=True,
                         seed=cfg.train_fusion.seed)
    losses = reference_steps(model, ds, collate_pairs, end_to_end_loss,
                             dataclasses.replace(train_plan(cfg.train_fusion), steps=1),
                             np.asarray(ing["samples/scene"][:])[rows], steps=1)
    assert_state_close(ckpt["model"], model.state_dict())
    np.testing.assert_allclose(logged_losses(out), losses, rtol=1e-9)
    assert (out.with_name("e2e-ddp.encoder.pt")).is_file()


def test_sync_batchnorm_converts_every_batchnorm_of_both_models(w):
    from pipelines.model.encoder import EncoderModel
    from pipelines.model.fusion import FusionDetector

    for model in (EncoderModel(w["cfg"]), FusionDetector(w["cfg"], 1)):
        before = model.state_dict()
        sync_batchnorm(model)
        norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        assert norms and all(type(m) is SyncBatchNorm for m in norms)
        assert model.state_dict().keys() == before.keys()


# ----------------------------------------------------------------------------- sharded data stages
def features_args(w, out: str) -> list[str]:
    return ["features", "--ingest", w["ingest"], "--encoder", str(w["encoder"]), "--out", out, "--device", "cpu",
            "-q"]


def costvolume_args(w, out: str) -> list[str]:
    return ["costvolume", "--frames", "1", "--features", w["features"], "--ingest", w["ingest"], "--encoder",
            str(w["encoder"]), "--out", out, "--device", "cpu", "-q"]


def test_features_two_shards_one_after_the_other_equal_one_process(w):
    out = str(w["root"] / "features-shards.zarr")
    features(w["ingest"], w["encoder"], out, report=False, overwrite=False, resume=False, device="cpu",
             run=StageRun("f", **Q), shard="1/2")
    assert stores.state(out) is False  # the other shard's scenes are still missing
    done = stores.rows_done(stores.open_store(out))
    assert 0 < done.sum() < len(done)
    features(w["ingest"], w["encoder"], out, report=False, overwrite=False, resume=False, device="cpu",
             run=StageRun("f", **Q), shard="0/2")
    assert stores.state(out) is True
    assert_same_stores(w["features"], out)


def test_costvolume_shards_started_together_equal_one_process(w):
    """A job array: both shards start at once, race to create the store, and the last one completes it."""
    out = str(w["root"] / "cv-shards.zarr")
    procs = [subprocess.Popen([sys.executable, "-m", "sfcli", *costvolume_args(w, out), "--shard", f"{i}/2"],
                              stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
             for i in (0, 1)]
    for p in procs:
        assert p.wait(300) == 0, p.stderr.read()
    assert stores.state(out) is True
    assert not list(w["root"].glob("cv-shards.zarr.creating-*"))
    assert_same_stores(w["cv"], out)


@pytest.mark.parametrize("stage", ["features", "costvolume"])
def test_torchrun_data_stage_two_ranks_equal_one_process(w, stage):
    out = str(w["root"] / f"{stage}-torchrun.zarr")
    args = features_args(w, out) if stage == "features" else costvolume_args(w, out)
    run_cli(*args, ranks=2)
    assert stores.state(out) is True
    assert_same_stores(w["features"] if stage == "features" else w["cv"], out)
    run_cli(*args, "--overwrite", ranks=2)  # rank 0 alone replaces the store, the other rank joins it
    assert_same_stores(w["features"] if stage == "features" else w["cv"], out)


def test_shard_refusals_are_one_line(w):
    out = str(w["root"] / "cv-refused.zarr")
    for extra, needle in ((["--shard", "2/2"], "0 <= i < n"), (["--shard", "a/b"], "expected i/n"),
                          (["--shard", "0/9"], "only 4 scenes"), (["--shard", "0/2", "--overwrite"], "--overwrite")):
        proc = subprocess.run([sys.executable, "-m", "sfcli", *costvolume_args(w, out), *extra], capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    assert stores.state(out) is None
    done = str(w["cv"])
    proc = subprocess.run([sys.executable, "-m", "sfcli", *costvolume_args(w, done), "--shard", "0/2"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "complete" in proc.stderr


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (read from /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


def test_torchrun_training_killed_then_resumed_equals_uninterrupted(w):
    """SIGKILL the whole torchrun job once rank 0 has saved its resume state, rerun with --resume under torchrun:
    the checkpoint equals an uninterrupted torchrun run's (same ranks, same arithmetic)."""
    import signal
    import time

    cfg = dataclasses.replace(w["cfg"], train_encoder=dataclasses.replace(w["cfg"].train_encoder, steps=4,
                                                                          checkpoint_every=2))
    config = w["root"] / "four-steps.toml"
    config.write_text(config_to_toml(cfg))
    def args(out: Path) -> list[str]:
        return ["train", "--stage", "encoder", "--ingest", w["ingest"], "--out", str(out), "--config", str(config),
                "--device", "cpu"]
    whole, killed = w["root"] / "enc-whole.pt", w["root"] / "enc-killed.pt"
    run_cli(*args(whole), ranks=2)
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m", "sfcli"]
    proc = subprocess.Popen([*launcher, *args(killed), "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    resume = killed.with_name(killed.name + ".resume")
    deadline = time.monotonic() + 300
    while not resume.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    for pid in [*descendants(proc.pid), proc.pid]:  # the ranks run in sessions of their own
        os.kill(pid, signal.SIGKILL)
    proc.wait()
    assert resume.exists() and not killed.exists(), "the job ended before it could be killed part-way"
    assert load_checkpoint(resume)["step"] == 2
    run_cli(*args(killed), "--resume", ranks=2)
    a, b = load_checkpoint(whole), load_checkpoint(killed)
    assert b["step"] == 4 and not resume.exists()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    by_step = [{r["step"]: r["loss"] for r in map(json.loads, ckpt.with_name(ckpt.stem + ".log.jsonl").read_text()
                                                  .splitlines())} for ckpt in (whole, killed)]
    assert by_step[0][1] == by_step[1][1] and by_step[0][4] == by_step[1][4]  # the resumed run also logs step 3


def test_a_shard_of_another_encoder_or_frames_is_refused(w):
    out = str(w["root"] / "features-mixed.zarr")
    features(w["ingest"], w["encoder"], out, report=False, overwrite=False, resume=False, device="cpu",
             run=StageRun("f", **Q), shard="0/2")
    other = w["root"] / "encoder-other.pt"
    train_encoder(w["ingest"], other, dataclasses.replace(w["cfg"], train_encoder=dataclasses.replace(
        w["cfg"].train_encoder, steps=1)), split=None, overwrite=False, resume=False, device="cpu",
            run=StageRun("t", **Q))
    with pytest.raises(distributed.StageError, match="another encoder"):
        features(w["ingest"], other, out, report=False, overwrite=False, resume=False, device="cpu",
                 run=StageRun("f", **Q), shard="1/2")
    assert stores.state(out) is False
    cv = str(w["root"] / "cv-mixed.zarr")
    costvolume(w["features"], w["ingest"], w["encoder"], 1, cv, overwrite=False, resume=False, device="cpu",
               run=StageRun("c", **Q),
                      shard="0/2")
    with pytest.raises(distributed.StageError, match="frames differs"):
        costvolume(w["features"], w["ingest"], w["encoder"], 2, cv, overwrite=False, resume=False, device="cpu",
                   run=StageRun("c", **Q),
                          shard="1/2")
    assert stores.state(cv) is False


def test_shards_at_a_url_wait_for_shard_0_to_create_the_store(w):
    """Object stores have no atomic rename: at a URL only shard 0 creates; the others wait (or say why)."""
    url = f"memory://shards-{w['root'].name}/cv.zarr"
    created = []
    with pytest.raises(distributed.StageError, match="shard 0 has not created"):
        stores._create_once(url, lambda loc: created.append(loc), shard=1, wait_s=0.2)
    assert not created and stores.state(url) is None
    for i in (0, 1):
        costvolume(w["features"], w["ingest"], w["encoder"], 1, url, overwrite=False, resume=False, device="cpu",
                          run=StageRun("c", **Q), shard=f"{i}/2")
    assert stores.state(url) is True
    assert_same_stores(w["cv"], url)
