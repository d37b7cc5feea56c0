"""``sfcli demo --budget``: the two training phases sized to a wall-clock budget on the machine at hand.

The demo's stages other than training (synth, ingest, features, costvolume, eval) have a fixed amount of work; the
two training phases have as many steps as the recipe says. On a CPU where a step costs 3x what it costs on the CPU
the recipe was sized on, the fixed recipe overruns its 15 minutes 2-3x. With a budget, each phase is timed on this
machine just before it runs (a few steps of the real stage into a scratch directory, the first one not counted) and
given the steps that fit:

- phase 1, after ingest: the time left, less an estimate of what follows it (features, costvolume, the held-out and
  final evals, phase 2 at the recipe's ratio of steps), all in units of the measured phase-1 step;
- phase 1, once its steps are done: where its lr schedule is constant (a longer run's first steps are the same steps),
  the time left is re-estimated from phase 1's real seconds per step (its own log: data and held-out evals
  included) and phase 1 is resumed to more steps where they fit, so the probe's slack is not left unused;
- phase 2, after costvolume: timed itself, its steps what fits before the final eval, never more than its recipe's
  (phase 2 memorises small training sets past them), so time the estimate left over goes to phase 2.

Both phases keep the recipe's number of held-out evaluations. The choice is printed with the ``--set`` flags
that reproduce it (a budgeted phase is an ordinary run of those steps) and kept in ``budget.json`` in the work
directory, which a rerun reuses so that an interrupted phase resumes with the steps it started with.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from pipelines.core import stores
from pipelines.core.config import Config, TrainConfig
from pipelines.core.contract import StageError, StageRun
from pipelines.core.trainer import training_log
from pipelines.data.splits import split_rows

DEMO_BUDGET_S = 15 * 60.0      # ``sfcli demo``'s default budget (the demo recipe only; fixed recipes keep theirs)
PROBE_STEPS = 4                # steps a probe runs; the first (allocations, kernel choice) is not counted
MIN_STEPS = 10                 # the fewest steps a phase gets, whatever the budget (a shorter recipe keeps its own)
MAX_SCALE = 4.0                # phase 1 never runs more than 4x its recipe's steps (fast machines)
# How the probes' figures become the stages' costs: ratios measured in this project's demo runs on a 2-core Xeon
# with AVX-512 only (float32) and checked against the stage times of a run on a 2-core Xeon with AMX (bfloat16
# training), rounded up (docs/experiments/demo.md, "How the budget decides"). ``s1`` / ``s2``: a probe's seconds per
# phase-1 / phase-2 step; ``f``: a probe's seconds per features frame.
STEP_SLACK = 1.15              # a real step over its probe's (phase 1 1.08; phase 2, data-heavy, 1.37 over 10 steps)
FRAME_SLACK = 1.2              # a real features frame over its probe's (1.18)
EVAL_SHARE = 1.4               # a held-out or final eval, seconds per scored sample, in features frames (0.8-1.4)
COSTVOLUME_SHARE = 0.35        # costvolume over every frame, relative to features (0.14; 0.33 on the AMX CPU)
PHASE2_STEP_SHARE = 0.75       # a phase-2 step relative to a phase-1 step (0.71; 0.62 on the AMX CPU)
DEPTH_STEP_SHARE = 0.65        # a depth warm-up step relative to a whole phase-1 step (0.42-0.46 s vs 0.70-0.72 s on
                               # the AVX2 EPYC: docs/experiments/demo.md)
SETUP_STEPS = 12               # a training stage's probe, model and data set-up, final checkpoint and curves, in its
                               # own steps (23 and 12 measured)
MARGIN = 0.04                  # of the budget, kept free
EXTEND_MIN_SHARE = 0.05        # phase 1 is resumed to more steps only for at least this share of its steps


def parse_budget(text: str) -> float | None:
    """``"15m"`` / ``"900"`` / ``"900s"`` / ``"1h"`` -> seconds; ``"none"`` -> None (the fixed recipe)."""
    if text.strip().lower() == "none":
        return None
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smh]?)\s*", text.lower())
    if not m or float(m.group(1)) <= 0:
        raise StageError(f"--budget {text!r}: give a duration such as 15m, 900s, 1h or 900, or none")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600}[m.group(2)]


def probe_step_seconds(log: Path, batch: int) -> float:
    """Seconds per step after the first, from a probe's training log (a record every step, one rank, ``batch``
    samples a step: each record's ``samples_per_s`` counts from the start of the first step)."""
    steps = [r for r in map(json.loads, filter(str.strip, log.read_text().splitlines())) if "samples_per_s" in r]
    if len(steps) < 2:
        raise StageError(f"{log}: a probe needs at least 2 logged steps, it has {len(steps)}")
    first, last = steps[0], steps[-1]
    elapsed = [r["step"] * batch / r["samples_per_s"] for r in (first, last)]
    return (elapsed[1] - elapsed[0]) / (last["step"] - first["step"])


@dataclass(frozen=True)
class Workload:
    """What follows phase 1 in the demo, counted in samples and steps."""

    samples: int                 # every sample of the ingest store (features and costvolume encode each)
    val_samples: int             # each held-out or final eval scores these
    evals: int                   # held-out evaluations of both phases, plus the final eval


def after_phase1_s(s1: float, f: float, work: Workload, phase2_steps: int) -> float:
    """Estimated seconds of what follows phase 1's steps (its own wrap-up, features, costvolume, the evals, phase 2's
    set-up and ``phase2_steps`` steps) from the real phase-1 step ``s1`` and features frame ``f``."""
    encode = work.samples * f * (1 + COSTVOLUME_SHARE)
    evals = work.evals * work.val_samples * EVAL_SHARE * f
    return encode + evals + SETUP_STEPS * s1 + (SETUP_STEPS + phase2_steps) * PHASE2_STEP_SHARE * s1


def mean_step_share(depth_share: float) -> float:
    """A phase-1 step on average relative to a whole one, where ``depth_share`` of the steps are depth-only."""
    return 1.0 - depth_share * (1.0 - DEPTH_STEP_SHARE)


def phase1_steps(left_s: float, s1: float, f: float, *, recipe: tuple[int, int], work: Workload,
                 depth_share: float = 0.0) -> int:
    """Phase-1 steps that leave room for the rest at the recipe's ratio of steps (``recipe``: phase 1, phase 2),
    from the probes' ``s1`` (a whole step) and ``f``; ``depth_share`` of the steps are the cheaper depth warm-up."""
    r1, r2 = recipe
    s1, f = STEP_SLACK * s1, FRAME_SLACK * f
    scale = (left_s - after_phase1_s(s1, f, work, 0)) / (r1 * s1 * mean_step_share(depth_share)
                                                        + r2 * PHASE2_STEP_SHARE * s1)
    return int(max(min(MIN_STEPS, r1), min(MAX_SCALE * r1, math.floor(scale * r1))))


def extra_phase1_steps(left_s: float, s1: float, f: float, *, done: int, recipe: tuple[int, int],
                       work: Workload) -> int:
    """Steps to add to a finished phase 1 of ``done`` steps whose real step took ``s1`` seconds, leaving room for
    the rest (:func:`after_phase1_s` with the extension's own set-up and phase 2 at its recipe's steps) from the
    features probe's ``f``; 0 where fewer than :data:`MIN_STEPS` or :data:`EXTEND_MIN_SHARE` of ``done`` fit."""
    r1, r2 = recipe
    rest = left_s - after_phase1_s(s1, FRAME_SLACK * f, work, r2)
    extra = min(int(MAX_SCALE * r1) - done, math.floor(rest / s1)) if rest > 0 else 0
    return extra if extra >= max(MIN_STEPS, EXTEND_MIN_SHARE * done) else 0


def extendable(t: TrainConfig) -> bool:
    """Whether a longer run of ``t`` takes the same first steps (a constant learning rate, counted in steps)."""
    return t.lr_schedule == "constant" and t.epochs <= 0


def phase2_steps(left_s: float, s2: float, *, planned: int, eval_s: float) -> int:
    """Phase-2 steps that fit, with the stage's set-up, before the final eval (``eval_s``), at most ``planned``; from
    the probe's ``s2``."""
    s2 = STEP_SLACK * s2
    return int(max(min(MIN_STEPS, planned), min(planned, math.floor((left_s - eval_s - SETUP_STEPS * s2) / s2))))


def scaled_eval_every(t: TrainConfig, steps: int) -> int:
    """The recipe's number of held-out evaluations over ``steps`` (0 stays 0)."""
    if t.eval_every <= 0:
        return 0
    return max(1, math.ceil(steps / max(1, t.steps // t.eval_every)))


def scaled_depth_warmup(t: TrainConfig, steps: int) -> int:
    """The recipe's share of depth-only steps (``depth_warmup``) over ``steps``, leaving at least one step of
    detection (0 stays 0)."""
    return min(steps - 1, round(t.depth_warmup * steps / max(1, t.steps))) if t.depth_warmup else 0


def with_steps(cfg: Config, section: str, steps: int, eval_every: int, depth_warmup: int = 0) -> Config:
    """``cfg`` with ``[section]``'s steps, eval_every and depth_warmup replaced (epochs cleared: steps are what
    counts)."""
    t = dataclasses.replace(getattr(cfg, section), steps=steps, epochs=0.0, eval_every=eval_every,
                            depth_warmup=depth_warmup)
    return dataclasses.replace(cfg, **{section: t})


def probe_config(cfg: Config, section: str) -> Config:
    """``cfg`` for a probe of ``[section]``: :data:`PROBE_STEPS` whole steps (no depth warm-up: the sizing counts
    its cheaper steps as whole ones), a log record each, no eval, no checkpoint."""
    t = dataclasses.replace(getattr(cfg, section), steps=PROBE_STEPS, epochs=0.0, eval_every=0, log_every=1,
                            checkpoint_every=10 ** 9, depth_warmup=0)
    return dataclasses.replace(cfg, **{section: t})


@contextmanager
def scratch_dir(path: Path) -> Iterator[Path]:
    """An empty directory for probes, removed afterwards."""
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def probe(train: Callable[[Config, Path], object], cfg: Config, section: str, scratch: Path) -> float:
    """Seconds per step of ``train(probe_config, scratch / "probe.pt")``."""
    out = scratch / "probe.pt"
    train(probe_config(cfg, section), out)
    return probe_step_seconds(training_log(out), getattr(cfg, section).batch_size)


def held_out_evals(t: TrainConfig) -> int:
    """How many held-out evaluations a training section's recipe runs."""
    return t.steps // t.eval_every if t.eval_every > 0 else 0


def workload(ingest_url: str, cfg: Config) -> Workload:
    """The demo's work after phase 1 on this ingest store and recipe."""
    store = stores.open_store(ingest_url)
    evals = held_out_evals(cfg.train_encoder) + held_out_evals(cfg.train_fusion) + 1
    return Workload(int(store["samples/split"].shape[0]), int(len(split_rows(store, None, "val"))), evals)


class Budget:
    """The demo's wall-clock budget: the deadline, the steps chosen so far and where they are kept."""

    def __init__(self, seconds: float, record: Path, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.seconds, self.record, self.clock = seconds, Path(record), clock
        self.start = clock()
        self.chosen: dict = json.loads(self.record.read_text()) if self.record.is_file() else {}
        self.scratch = self.record.with_name(".budget-probe")

    def left(self) -> float:
        return self.seconds - (self.clock() - self.start)

    def keep(self, section: str, entry: dict) -> None:
        self.chosen = {**self.chosen, "budget_s": self.chosen.get("budget_s", self.seconds), section: entry}
        self.record.write_text(json.dumps(self.chosen, indent=1) + "\n")

    def reused(self, cfg: Config, section: str, run: StageRun) -> Config | None:
        """``cfg`` with the steps an earlier run of this work directory chose for ``section``, if it chose any."""
        if section not in self.chosen:
            return None
        e = self.chosen[section]
        run.say(f"budget: {section} keeps the {e['steps']} steps chosen before ({self.record})")
        return with_steps(cfg, section, e["steps"], e["eval_every"], e.get("depth_warmup", 0))

    def choose(self, cfg: Config, section: str, steps: int, s_per_step: float, run: StageRun, *,
               depth_warmup: int | None = None, **measured) -> Config:
        """Record (with ``measured`` seconds) and print ``steps`` for ``section``; ``cfg`` with them. Its depth
        warm-up is ``depth_warmup``, or the recipe's share of ``steps``."""
        t = getattr(cfg, section)
        every = scaled_eval_every(t, steps)
        warm = scaled_depth_warmup(t, steps) if depth_warmup is None else depth_warmup
        flags = f"--set {section}.steps={steps} --set {section}.eval_every={every}"  # with --budget none
        flags += f" --set {section}.epochs=0" if t.epochs > 0 else ""
        flags += f" --set {section}.depth_warmup={warm}" if warm != t.depth_warmup else ""
        self.keep(section, {"steps": steps, "eval_every": every, "depth_warmup": warm, "recipe_steps": t.steps,
                            "probe_s_per_step": round(s_per_step, 4),
                            **{k: round(v, 4) for k, v in measured.items()}, "left_s": round(self.left(), 1),
                            "set": flags})
        run.say(f"budget {self.seconds / 60:g} min, {max(0.0, self.left()):.0f} s left: {section} at "
                f"{s_per_step:.2f} s/step -> {steps} steps (recipe {t.steps}); as a fixed run: --budget none {flags}")
        return with_steps(cfg, section, steps, every, warm)

    def finish(self) -> dict:
        """Record this run's wall time against the budget; the whole record."""
        self.keep("wall", {"this_run_s": round(self.seconds - self.left(), 1)})
        return self.chosen

    def phase1(self, cfg: Config, ingest_url: str, train: Callable[[Config, Path], object],
               frame: Callable[[Path, Path], float], run: StageRun) -> Config:
        """``cfg`` with phase 1's steps: reused, or fitted to what is left from a probe of phase 1 (``train``) and
        of one features frame (``frame(probe_checkpoint, scratch_store)``)."""
        kept = self.reused(cfg, "train_encoder", run)
        if kept is not None:
            return kept
        with scratch_dir(self.scratch) as d:
            s1 = probe(train, cfg, "train_encoder", d)
            f = frame(d / "probe.pt", d / "features.zarr")
        t = cfg.train_encoder
        steps = phase1_steps(self.left() - MARGIN * self.seconds, s1, f, recipe=(t.steps, cfg.train_fusion.steps),
                             work=workload(ingest_url, cfg), depth_share=t.depth_warmup / t.steps)
        return self.choose(cfg, "train_encoder", steps, s1, run, frame_s=f)

    def extended_phase1(self, cfg: Config, done: Config, ingest_url: str, s1: float, run: StageRun) -> Config | None:
        """The recipe ``cfg`` with more phase-1 steps than the finished run of ``done``, whose real steps took
        ``s1`` seconds each, where they left time and its lr schedule allows it; None otherwise (or once extended)."""
        entry, t = self.chosen.get("train_encoder", {}), done.train_encoder
        if not entry or "extended_from" in entry or not extendable(t):
            return None
        whole_s = s1 / mean_step_share(t.depth_warmup / t.steps)  # what an added (whole) step costs
        extra = extra_phase1_steps(self.left() - MARGIN * self.seconds, whole_s, entry["frame_s"], done=t.steps,
                                   recipe=(cfg.train_encoder.steps, cfg.train_fusion.steps),
                                   work=workload(ingest_url, cfg))
        if not extra:
            return None
        run.say(f"budget: phase 1's {t.steps} steps took {s1:.2f} s each (its probe {entry['probe_s_per_step']:.2f}"
                f" s): {extra} more fit, resuming it")
        return self.choose(cfg, "train_encoder", t.steps + extra, entry["probe_s_per_step"], run,
                           depth_warmup=t.depth_warmup, frame_s=entry["frame_s"], real_s_per_step=s1,
                           extended_from=t.steps)  # its first steps are the finished run's, warm-up included

    def phase2(self, cfg: Config, ingest_url: str, train: Callable[[Config, Path], object], run: StageRun) -> Config:
        """``cfg`` with phase 2's steps: reused, or fitted before the final eval from a probe of phase 2."""
        kept = self.reused(cfg, "train_fusion", run)
        if kept is not None:
            return kept
        with scratch_dir(self.scratch) as d:
            s2 = probe(train, cfg, "train_fusion", d)
        f = self.chosen.get("train_encoder", {}).get("frame_s", 0.0)
        val = workload(ingest_url, cfg).val_samples
        eval_s = (1 + held_out_evals(cfg.train_fusion)) * val * EVAL_SHARE * FRAME_SLACK * f
        # at most the recipe's steps: past them phase 2 memorises small training sets
        steps = phase2_steps(self.left() - MARGIN * self.seconds, s2, planned=cfg.train_fusion.steps, eval_s=eval_s)
        return self.choose(cfg, "train_fusion", steps, s2, run)
