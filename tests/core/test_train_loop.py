"""The shared training loop: deterministic batches, exact resume, logs and loss curve."""
import dataclasses
import functools
import json
import math

import numpy as np
import pytest
import torch

from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.contract import StageRun
from pipelines.core.distributed import Ranks
from pipelines.core.trainer import (
    Ema,
    TrainPlan,
    _Batches,
    batch_order,
    copy_numbers,
    fit,
    learning_rate,
    rank_items,
    rank_share,
    resume_path,
    schedule,
)
from pipelines.data.cbgs import balanced_items, draw_counts
from pipelines.evaluation.plots import write_training_curves


class Toy(torch.utils.data.Dataset):
    """y = 3x + noise drawn from (index, epoch): augmentation randomness is replayable."""

    def __len__(self):
        return 10

    def __getitem__(self, key):
        i, epoch, *copy = key  # a balanced list's repeat carries its copy number
        rng = np.random.default_rng([i, epoch, *copy])
        x = np.float32(i) / 10
        return {"x": torch.tensor([x]), "y": torch.tensor([3 * x + 0.01 * rng.normal()], dtype=torch.float32)}


# Toy's items as a CBGS table: item i holds class i % 3, items 0 and 1 class 3 too -> 3 draws of each class
TOY_CLASSES = np.zeros((10, 4), bool)
TOY_CLASSES[np.arange(10), np.arange(10) % 3] = True
TOY_CLASSES[:2, 3] = True
TOY_SCENES = np.array([0, 0, 0, 1, 1, 1, 2, 2, 3, 3])  # two ranks: items 0 1 2 6 7 and 3 4 5 8 9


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


def test_epochs_of_changing_length_are_scheduled_back_to_back_and_resume_anywhere():
    sizes = [5, 9, 4, 7]                      # batches of 2: 2, 4, 2, 3 an epoch
    plan = dataclasses.replace(_plan(12), batch_size=2)
    whole = list(schedule(plan, 0, 0, epoch_size=lambda e: sizes[e % 4]))
    assert [s for s, _, _ in whole] == list(range(12))
    assert [e for _, e, _ in whole] == [0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 3, 4]
    assert [x.tolist() for x in whole[2][2:]] == [batch_order(9, 2, plan.seed, 1)[0].tolist()]
    for start in range(12):
        tail = list(schedule(plan, 0, start, epoch_size=lambda e: sizes[e % 4]))
        assert [(s, e, x.tolist()) for s, e, x in tail] == [(s, e, x.tolist()) for s, e, x in whole[start:]]
    plain = [(s, e, x.tolist()) for s, e, x in schedule(plan, 10, 3)]
    assert plain == [(s, e, x.tolist()) for s, e, x in schedule(plan, 10, 3, epoch_size=lambda e: 10)]


def test_a_balanced_epoch_is_split_between_ranks_as_the_items_are():
    assert draw_counts(TOY_CLASSES).tolist() == [3, 3, 3, 3]
    shares = [rank_items(10, TOY_SCENES, Ranks(r, 2), 2) for r in (0, 1)]
    for epoch in range(6):
        drawn = balanced_items(TOY_CLASSES, 3, epoch)
        parts = [rank_share(drawn, items, 2, epoch) for items in shares]
        assert sorted(np.concatenate(parts).tolist()) == sorted(drawn.tolist())   # every entry, repeats too, once
        assert all(set(p.tolist()) <= set(items.tolist()) for p, items in zip(parts, shares))
    assert [len(rank_share(balanced_items(TOY_CLASSES, 3, e), shares[0], 2, e)) for e in range(4)] == [9, 7, 9, 7]
    with pytest.raises(Exception, match="epoch 0's class-balanced list holds 3 samples of this rank's scenes, fewer "
                                        "than batch_size 4"):
        rank_share(balanced_items(TOY_CLASSES, 3, 0), shares[1], 4, 0)


def test_the_sampler_draws_each_epoch_from_its_share_of_the_balanced_list():
    plan = dataclasses.replace(_plan(10), batch_size=2)
    items = functools.partial(balanced_items, TOY_CLASSES, plan.seed)
    mine = rank_items(10, TOY_SCENES, Ranks(0, 2), 2)
    got = list(_Batches(plan, mine, 0, epoch_items=items))
    share = rank_share(items(0), mine, 2, 0)                              # 9 entries: 4 batches, then epoch 1
    copies = copy_numbers(share)                                          # a repeat's key carries its copy number
    assert got[:4] == [[(int(share[i]), 0) + ((int(copies[i]),) if copies[i] else ()) for i in b]
                       for b in batch_order(len(share), 2, plan.seed, 0)]
    assert got[4][0][1] == 1 and len(got) == 10
    assert list(_Batches(plan, mine, 6, epoch_items=items)) == got[6:]
    plain = list(_Batches(plan, mine, 0))                                 # without a list: the items, each once
    assert [[i for i, _ in b] for b in plain[:2]] == [mine[b].tolist() for b in batch_order(5, 2, plan.seed, 0)]


def test_copy_numbers_count_earlier_entries_of_the_same_index():
    assert copy_numbers(np.array([5, 3, 5, 5, 3, 9])).tolist() == [0, 0, 1, 2, 1, 0]
    assert copy_numbers(np.zeros(0, np.int64)).tolist() == []


class Kill(Exception):
    """Stands in for SIGKILL part-way through a run."""


@pytest.mark.parametrize("lr_schedule, balanced", [("constant", False), ("cosine", False), ("constant", True)])
def test_resume_continues_exactly(tmp_path, lr_schedule, balanced):
    plan = _plan(7, lr_schedule, warmup_steps=2)
    # balanced: each epoch the 12-long class-balanced list of TOY_CLASSES (3 batches), so 7 steps span 3 epochs
    items = functools.partial(balanced_items, TOY_CLASSES, plan.seed) if balanced else None
    torch.manual_seed(0)
    ref = torch.nn.Linear(1, 1)
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    fit(ref, Toy(), collate, loss_fn, plan, tmp_path / "ref.pt", resume=False, run=StageRun("t", quiet=True),
        meta={}, epoch_items=items)

    calls = {"n": 0}

    def dying_loss(model, batch):
        calls["n"] += 1
        if calls["n"] == 5:  # dies during step 5, after the checkpoint at step 3
            raise Kill()
        return loss_fn(model, batch)

    part, out = torch.nn.Linear(1, 1), tmp_path / "run.pt"
    part.load_state_dict(init)
    with pytest.raises(Kill):
        fit(part, Toy(), collate, dying_loss, plan, out, resume=False, run=StageRun("t", quiet=True), meta={},
            epoch_items=items)
    assert not out.exists() and int(load_checkpoint(resume_path(out))["step"]) == 3
    with pytest.raises(Exception, match="nothing to resume"):
        fit(torch.nn.Linear(1, 1), Toy(), collate, loss_fn, _plan(7), tmp_path / "other.pt", resume=True,
            run=StageRun("t", quiet=True), meta={})

    resumed = torch.nn.Linear(1, 1)  # fresh weights: everything must come from the resume state
    fit(resumed, Toy(), collate, loss_fn, plan, out, resume=True, run=StageRun("t", quiet=True), meta={},
        epoch_items=items)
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


class TwoParts(torch.nn.Module):
    """y = lin(x) + offset: a warm-up loss of ``lin`` alone leaves ``offset`` without a gradient."""

    def __init__(self):
        super().__init__()
        self.lin, self.offset = torch.nn.Linear(1, 1), torch.nn.Parameter(torch.tensor([0.5]))

    def forward(self, x, *, first_part: bool = False):  # B x 1 -> B x 1
        return self.lin(x) if first_part else self.lin(x) + self.offset


def first_part_loss(model, batch):
    loss = ((model(batch["x"], first_part=True) - batch["y"]) ** 2).mean()
    return loss, {"loss_first": float(loss.detach())}


def test_the_first_steps_train_on_their_own_loss_and_resume_across_the_switch(tmp_path):
    plan = dataclasses.replace(_plan(7), weight_decay=0.1)
    torch.manual_seed(0)
    ref = TwoParts()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    fit(ref, Toy(), collate, loss_fn, plan, tmp_path / "ref.pt", resume=False, run=StageRun("t", quiet=True),
        meta={}, first_loss=(4, first_part_loss))
    log = [json.loads(x) for x in (tmp_path / "ref.log.jsonl").read_text().splitlines()]
    assert ["loss_first" in r for r in log] == [True] * 4 + [False] * 3
    assert ["loss_mse" in r for r in log] == [False] * 4 + [True] * 3
    assert float(ref.offset) != 0.5  # trained from step 4 on

    four = TwoParts()  # the first 4 steps alone: AdamW skips the part without a gradient (no weight decay either)
    four.load_state_dict(init)
    fit(four, Toy(), collate, loss_fn, dataclasses.replace(plan, steps=4), tmp_path / "four.pt", resume=False,
        run=StageRun("t", quiet=True), meta={}, first_loss=(4, first_part_loss))
    assert float(four.offset) == 0.5 and not torch.equal(four.lin.weight, init["lin.weight"])

    calls = {"n": 0}

    def dying(model, batch):  # dies in step 5 (the second of the main loss), after the checkpoint at step 3
        calls["n"] += 1
        if calls["n"] == 2:
            raise Kill()
        return loss_fn(model, batch)

    part, out = TwoParts(), tmp_path / "run.pt"
    part.load_state_dict(init)
    with pytest.raises(Kill):
        fit(part, Toy(), collate, dying, plan, out, resume=False, run=StageRun("t", quiet=True), meta={},
            first_loss=(4, first_part_loss))
    resumed = TwoParts()
    fit(resumed, Toy(), collate, loss_fn, plan, out, resume=True, run=StageRun("t", quiet=True), meta={},
        first_loss=(4, first_part_loss))
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, rtol=0, atol=0)
