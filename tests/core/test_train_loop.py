"""The shared training loop: deterministic batches, exact resume, logs and loss curve."""
import json
import math

import numpy as np
import pytest
import torch

from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.contract import StageRun
from pipelines.core.trainer import Ema, TrainPlan, batch_order, fit, learning_rate, resume_path, schedule
from pipelines.evaluation.plots import write_training_curves


class Toy(torch.utils.data.Dataset):
    """y = 3x + noise drawn from (index, epoch): augmentation randomness is replayable."""

    def __len__(self):
        return 10

    def __getitem__(self, key):
        i, epoch = key
        rng = np.random.default_rng([i, epoch])
        x = np.float32(i) / 10
        return {"x": torch.tensor([x]), "y": torch.tensor([3 * x + 0.01 * rng.normal()], dtype=torch.float32)}


def collate(items):
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def loss_fn(model, batch):
    loss = ((model(batch["x"]) - batch["y"]) ** 2).mean()
    return loss, {"loss_mse": float(loss.detach())}


def _plan(steps, lr_schedule="constant", warmup_steps=0):
    return TrainPlan(steps=steps, batch_size=4, lr=0.05, weight_decay=0.0, grad_clip=5.0, seed=3, log_every=1,
                     checkpoint_every=3, lr_schedule=lr_schedule, warmup_steps=warmup_steps)


def test_learning_rate_warms_up_then_follows_its_schedule():
    const, cos = _plan(10, "constant", 4), _plan(10, "cosine", 4)
    assert [learning_rate(const, s) for s in (0, 1, 3, 9)] == pytest.approx([0.0125, 0.025, 0.05, 0.05])
    # cosine over steps 4..9 of 10: progress (step - 4) / 6, lr 0 only after the last step
    assert [learning_rate(cos, s) for s in (0, 3, 4, 7, 9)] == pytest.approx(
        [0.0125, 0.05, 0.05, 0.025, 0.05 * 0.5 * (1 + np.cos(np.pi * 5 / 6))])
    assert learning_rate(_plan(10, "cosine"), 0) == pytest.approx(0.05)


def test_schedule_is_a_seeded_epoch_permutation():
    a = batch_order(10, 4, 3, 0)
    assert len(a) == 2 and len(set(np.concatenate(a))) == 8
    assert [x.tolist() for x in a] == [x.tolist() for x in batch_order(10, 4, 3, 0)]
    steps = list(schedule(_plan(5), 10, 2))
    assert [s for s, _, _ in steps] == [2, 3, 4] and steps[0][1] == 1


class Kill(Exception):
    """Stands in for SIGKILL part-way through a run."""


@pytest.mark.parametrize("lr_schedule", ["constant", "cosine"])
def test_resume_continues_exactly(tmp_path, lr_schedule):
    plan = _plan(7, lr_schedule, warmup_steps=2)
    torch.manual_seed(0)
    ref = torch.nn.Linear(1, 1)
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    fit(ref, Toy(), collate, loss_fn, plan, tmp_path / "ref.pt", resume=False, run=StageRun("t", quiet=True),
        meta={})

    calls = {"n": 0}

    def dying_loss(model, batch):
        calls["n"] += 1
        if calls["n"] == 5:  # dies during step 5, after the checkpoint at step 3
            raise Kill()
        return loss_fn(model, batch)

    part, out = torch.nn.Linear(1, 1), tmp_path / "run.pt"
    part.load_state_dict(init)
    with pytest.raises(Kill):
        fit(part, Toy(), collate, dying_loss, plan, out, resume=False, run=StageRun("t", quiet=True), meta={})
    assert not out.exists() and int(load_checkpoint(resume_path(out))["step"]) == 3
    with pytest.raises(Exception, match="nothing to resume"):
        fit(torch.nn.Linear(1, 1), Toy(), collate, loss_fn, _plan(7), tmp_path / "other.pt", resume=True,
            run=StageRun("t", quiet=True), meta={})

    resumed = torch.nn.Linear(1, 1)  # fresh weights: everything must come from the resume state
    fit(resumed, Toy(), collate, loss_fn, plan, out, resume=True, run=StageRun("t", quiet=True), meta={})
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, rtol=0, atol=0)
    final = load_checkpoint(out)
    assert final["complete"] is True and final["step"] == 7 and not resume_path(out).exists()
    log = [json.loads(x) for x in (tmp_path / "run.log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6, 7]  # step 4 was logged, dropped on resume, replayed
    assert [r["lr"] for r in log] == pytest.approx([learning_rate(plan, s) for s in range(7)])
    write_training_curves(tmp_path / "run.log.jsonl", tmp_path / "run.loss.png")  # what sfcli train draws after fit
    assert (tmp_path / "run.loss.png").stat().st_size > 1000


def test_training_lowers_the_loss(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(1, 1)
    fit(model, Toy(), collate, loss_fn, _plan(60), tmp_path / "m.pt", resume=False, run=StageRun("t", quiet=True),
        meta={})
    log = [json.loads(x) for x in (tmp_path / "m.log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 0.1 * log[0]["loss"]


def test_ema_tracks_the_weights_and_is_checkpointed(tmp_path):
    import dataclasses

    torch.manual_seed(0)
    model = torch.nn.Linear(1, 1)
    plan = dataclasses.replace(_plan(30), ema=0.9)
    fit(model, Toy(), collate, loss_fn, plan, tmp_path / "e.pt", resume=False, run=StageRun("t", quiet=True), meta={})
    ema = load_checkpoint(tmp_path / "e.pt")["ema"]
    assert set(ema) == set(model.state_dict())
    # The average lags the trained weight but has moved most of the way from the initial one.
    assert not torch.equal(ema["weight"], model.weight.detach())
    assert abs(float(ema["weight"]) - float(model.weight)) < 0.5


def test_the_ema_warm_up_is_the_references_exponential_momentum():
    model = torch.nn.Linear(1, 1)
    ema = Ema(model, 0.999, 2000)
    # momentum(x) = (1 - m) exp(-(1 + x) / 2000) + m with m = 0.001: ~1 at the start, -> 0.001
    assert ema.momentum(0) == pytest.approx(0.999 * math.exp(-1 / 2000) + 0.001)
    assert ema.momentum(1999) == pytest.approx(0.999 * math.exp(-1) + 0.001)
    assert ema.momentum(10 ** 6) == pytest.approx(0.001)
    assert Ema(model, 0.9).momentum(0) == pytest.approx(0.1)  # no warm-up: the constant decay
    with torch.no_grad():
        model.weight.fill_(2.0)
    before = float(ema.state["weight"])
    ema.update(model, 0)
    assert float(ema.state["weight"]) == pytest.approx(before + ema.momentum(0) * (2.0 - before))


def test_held_out_scores_are_of_the_averaged_weights(tmp_path):
    import dataclasses

    torch.manual_seed(0)
    model, seen = torch.nn.Linear(1, 1), []
    plan = dataclasses.replace(_plan(6), ema=0.5, eval_every=3)
    fit(model, Toy(), collate, loss_fn, plan, tmp_path / "e.pt", resume=False, run=StageRun("t", quiet=True),
        meta={}, scorer=lambda m: seen.append(float(m.weight)) or {"mean_ap": 0.0})
    ckpt = load_checkpoint(tmp_path / "e.pt")
    assert seen[-1] == float(ckpt["ema"]["weight"]) != float(ckpt["model"]["weight"])
    assert float(model.weight) == float(ckpt["model"]["weight"])  # the trained weights are back after scoring
