"""``sfcli demo --budget``: the steps each training phase gets from a measured step time and the time left (exact
numbers on made-up timings), the probe's reading of a training log and the record a rerun reuses. A budgeted demo
end to end (real probes, its phases ordinary runs of the steps it printed): tests/stages/demo/test_demo.py."""
from __future__ import annotations

import dataclasses
import json

import pytest

from pipelines.core.contract import StageError, StageRun
from pipelines.stages.demo import budget as b
from pipelines.stages.demo import budget_for, budgeted

WORK = b.Workload(samples=440, val_samples=40, evals=5)


@pytest.mark.parametrize("text, seconds", [("15m", 900.0), ("900", 900.0), ("900s", 900.0), ("1.5h", 5400.0),
                                           ("none", None), (" NONE ", None)])
def test_a_budget_is_read_as_seconds_or_none(text, seconds):
    assert b.parse_budget(text) == seconds


@pytest.mark.parametrize("text", ["abc", "0", "-3m", "15 min", ""])
def test_a_budget_that_is_not_a_duration_is_refused_in_one_line(text):
    with pytest.raises(StageError, match=r"--budget .*15m, 900s, 1h or 900, or none") as e:
        b.parse_budget(text)
    assert "\n" not in str(e.value)


def test_the_default_budget_is_the_demo_recipes_only():
    assert budget_for(None, None, None, None) == 900.0 and budget_for(None, "demo", None, None) == 900.0
    assert budget_for(None, "long", None, None) is None
    assert budget_for(None, None, "x.toml", None) is None
    assert budget_for("20m", "long", None, None) == 1200.0 and budget_for("none", None, None, None) is None


def test_the_probe_counts_steps_after_the_first(tmp_path):
    log = tmp_path / "probe.log.jsonl"
    elapsed = {1: 3.0, 2: 4.5, 3: 6.0, 4: 7.5}  # a 3 s first step, then 1.5 s a step; batch 2
    log.write_text("".join(json.dumps({"step": k, "loss": 1.0, "samples_per_s": 2 * k / t}) + "\n"
                           for k, t in elapsed.items()) + json.dumps({"step": 4, "eval": {}}) + "\n")
    assert b.probe_step_seconds(log, 2) == pytest.approx(1.5)
    log.write_text(json.dumps({"step": 1, "samples_per_s": 1.0}) + "\n")
    with pytest.raises(StageError, match="at least 2 logged steps, it has 1"):
        b.probe_step_seconds(log, 2)


def test_phase_one_gets_what_is_left_after_the_rest_at_the_recipes_ratio():
    # probes 2.0 s a step, 0.25 s a frame -> real 2.3 s, 0.3 s. Features + costvolume 440 x 0.3 x 1.35 = 178.2 s,
    # 5 evals of 40 samples at 1.4 frames = 84 s, the set-ups 12 x 2.3 x (1 + 0.75) = 48.3 s; the recipe's
    # 800 + 200 steps cost 800 x 2.3 + 200 x 0.75 x 2.3 = 2185 s; (700 - 310.5) / 2185 of 800 = 142.6
    assert b.phase1_steps(700.0, 2.0, 0.25, recipe=(800, 200), work=WORK) == 142
    assert b.after_phase1_s(2.3, 0.3, WORK, 200) == pytest.approx(310.5 + 345.0)
    assert b.phase1_steps(100.0, 2.0, 0.25, recipe=(800, 200), work=WORK) == b.MIN_STEPS
    assert b.phase1_steps(1e6, 2.0, 0.25, recipe=(800, 200), work=WORK) == 3200  # at most 4x the recipe
    assert b.phase1_steps(0.0, 2.0, 0.25, recipe=(6, 20), work=WORK) == 6        # never fewer than a short recipe
    # a quarter of the steps depth-only at 0.65 of a whole one: 800 x 2.3 x (1 - 0.25 x 0.35) + 345 = 2024 s
    assert b.phase1_steps(700.0, 2.0, 0.25, recipe=(800, 200), work=WORK, depth_share=0.25) == 153  # 153.95


def test_phase_two_fits_before_the_final_eval_and_never_grows():
    # probe 0.7 s -> 0.805 s a step, 12 of them for the set-up: (60 - 20 - 9.66) / 0.805 = 37.7
    assert b.phase2_steps(300.0, 0.7, planned=47, eval_s=20.0) == 47
    assert b.phase2_steps(60.0, 0.7, planned=47, eval_s=20.0) == 37
    assert b.phase2_steps(5.0, 0.7, planned=47, eval_s=20.0) == b.MIN_STEPS
    assert b.phase2_steps(5.0, 0.7, planned=4, eval_s=20.0) == 4


def test_a_finished_phase_one_gets_the_steps_its_real_step_leaves_room_for():
    # real 1.0 s a step, probe 0.25 s a frame -> 0.3 s. Features + costvolume 178.2 s, evals 84 s, the set-ups
    # 12 x 1.0 x (1 + 0.75) = 21 s, phase 2's 200 recipe steps 200 x 0.75 = 150 s: (600 - 433.2) / 1.0 = 166.8
    assert b.extra_phase1_steps(600.0, 1.0, 0.25, done=500, recipe=(800, 200), work=WORK) == 166
    assert b.extra_phase1_steps(445.0, 1.0, 0.25, done=500, recipe=(800, 200), work=WORK) == 0   # 11 < 5 % of 500
    assert b.extra_phase1_steps(458.5, 1.0, 0.25, done=500, recipe=(800, 200), work=WORK) == 25  # just 5 %
    assert b.extra_phase1_steps(100.0, 1.0, 0.25, done=500, recipe=(800, 200), work=WORK) == 0
    assert b.extra_phase1_steps(1e6, 1.0, 0.25, done=500, recipe=(800, 200), work=WORK) == 2700  # at most 4x


def test_only_a_constant_schedule_in_steps_is_extended(tiny_world):
    t = dataclasses.replace(tiny_world.cfg.train_encoder, lr_schedule="constant", epochs=0.0)
    assert b.extendable(t) and b.extendable(dataclasses.replace(t, warmup_steps=10))
    assert not b.extendable(dataclasses.replace(t, lr_schedule="cosine"))
    assert not b.extendable(dataclasses.replace(t, epochs=2.0))


def test_an_extension_is_recorded_once_with_its_real_step(tiny_world, tmp_path, monkeypatch):
    clock, record, run = Clock(), tmp_path / "budget.json", StageRun("t", True)
    budget = b.Budget(900.0, record, clock=clock)
    cfg = tiny_world.cfg
    phase1 = dataclasses.replace(cfg.train_encoder, steps=800, eval_every=400, lr_schedule="constant", epochs=0.0)
    recipe = dataclasses.replace(cfg, train_fusion=dataclasses.replace(cfg.train_fusion, steps=200),
                                 train_encoder=phase1)
    planned = budget.choose(recipe, "train_encoder", 500, 1.2, run, frame_s=0.25)
    monkeypatch.setattr(b, "workload", lambda url, cfg: WORK)
    clock.now += 900.0 - 36.0 - 600.0   # 600 s left after the 4 % margin, as in the test above
    longer = budget.extended_phase1(recipe, planned, "ingest", 1.0, run)
    assert (longer.train_encoder.steps, longer.train_encoder.eval_every) == (666, 333)   # 2 evals, as the recipe
    kept = json.loads(record.read_text())["train_encoder"]
    assert (kept["steps"], kept["extended_from"]) == (666, 500)
    assert (kept["real_s_per_step"], kept["probe_s_per_step"]) == (1.0, 1.2)
    assert "--set train_encoder.steps=666 --set train_encoder.eval_every=333" in kept["set"]
    assert budget.extended_phase1(recipe, longer, "ingest", 1.0, run) is None
    cosine = dataclasses.replace(recipe, train_encoder=dataclasses.replace(recipe.train_encoder, lr_schedule="cosine"))
    fresh = b.Budget(900.0, tmp_path / "other.json", clock=clock)
    planned = fresh.choose(cosine, "train_encoder", 500, 1.2, run, frame_s=0.25)
    assert fresh.extended_phase1(cosine, planned, "ingest", 1.0, run) is None


def test_a_depth_warm_up_keeps_its_share_its_probe_takes_whole_steps_and_an_extension_keeps_it(tiny_world, tmp_path,
                                                                                           monkeypatch):
    clock, record, run = Clock(), tmp_path / "budget.json", StageRun("t", True)
    budget = b.Budget(900.0, record, clock=clock)
    cfg = tiny_world.cfg
    phase1 = dataclasses.replace(cfg.train_encoder, steps=800, eval_every=400, lr_schedule="constant", epochs=0.0,
                                 depth_warmup=200)
    recipe = dataclasses.replace(cfg, train_fusion=dataclasses.replace(cfg.train_fusion, steps=200),
                                 train_encoder=phase1)
    assert b.probe_config(recipe, "train_encoder").train_encoder.depth_warmup == 0
    assert b.scaled_depth_warmup(phase1, 8) == 2
    assert b.scaled_depth_warmup(dataclasses.replace(phase1, depth_warmup=799), 10) == 9  # one detection step left
    planned = budget.choose(recipe, "train_encoder", 500, 1.2, run, frame_s=0.25)
    assert (planned.train_encoder.steps, planned.train_encoder.depth_warmup) == (500, 125)
    assert "--set train_encoder.depth_warmup=125" in json.loads(record.read_text())["train_encoder"]["set"]
    assert b.Budget(900.0, record).reused(recipe, "train_encoder", run).train_encoder.depth_warmup == 125
    monkeypatch.setattr(b, "workload", lambda url, cfg: WORK)
    clock.now += 900.0 - 36.0 - 600.0
    longer = budget.extended_phase1(recipe, planned, "ingest", 1.0, run)
    # the run's mean 1.0 s a step had a quarter of depth-only steps, so an added whole step costs 1 / 0.9125 s:
    # (600 - after_phase1_s(1.0959, 0.3, WORK, 200) = 449.6) / 1.0959 = 137 more, not the 166 of whole steps
    assert (longer.train_encoder.steps, longer.train_encoder.depth_warmup) == (637, 125)  # the same first steps


def test_the_held_out_evaluations_keep_their_number(tiny_world):
    t = dataclasses.replace(tiny_world.cfg.train_encoder, steps=800, eval_every=400)
    assert b.scaled_eval_every(t, 189) == 95 and b.scaled_eval_every(t, 800) == 400
    assert b.scaled_eval_every(dataclasses.replace(t, eval_every=0), 189) == 0


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_choice_is_kept_and_a_rerun_reuses_it(tiny_world, tmp_path):
    clock, record, run = Clock(), tmp_path / "budget.json", StageRun("t", True)
    first = b.Budget(900.0, record, clock=clock)
    clock.now += 300.0
    assert first.left() == 600.0
    cfg = first.choose(tiny_world.cfg, "train_encoder", 189, 2.0, run)
    assert (cfg.train_encoder.steps, cfg.train_encoder.epochs) == (189, 0.0)
    kept = json.loads(record.read_text())
    assert kept["budget_s"] == 900.0
    assert kept["train_encoder"]["steps"] == 189 and kept["train_encoder"]["left_s"] == 600
    assert "--set train_encoder.steps=189" in kept["train_encoder"]["set"]
    again = b.Budget(300.0, record, clock=clock)
    assert again.reused(tiny_world.cfg, "train_encoder", run).train_encoder.steps == 189
    assert again.reused(tiny_world.cfg, "train_fusion", run) is None


def test_a_phase_resumed_without_a_recorded_choice_keeps_its_recipe(tiny_world, tmp_path):
    budget = b.Budget(900.0, tmp_path / "budget.json")
    never = lambda c, r: pytest.fail("a resumed phase must not be re-planned")  # noqa: E731
    cfg = tiny_world.cfg
    assert budgeted(cfg, budget, "train_encoder", True, StageRun("t", True), never) is cfg
    assert budgeted(cfg, None, "train_encoder", False, StageRun("t", True), never) is cfg
