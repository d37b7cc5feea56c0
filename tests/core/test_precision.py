"""precision = "auto": bfloat16 only where the device runs it natively, float32 elsewhere (the CPU mocked both
ways); an explicit bfloat16 without native support says in one line what it costs."""
from __future__ import annotations

import pytest
import torch

from pipelines.core import precision as P
from pipelines.core.config import TrainConfig
from pipelines.core.contract import StageRun
from pipelines.stages.train import precision_record, train_plan

CPU = torch.device("cpu")


@pytest.fixture(params=[False, True], ids=["avx2-or-avx512", "amx"])
def native(request, monkeypatch) -> bool:
    """This CPU's bf16 probes mocked: none (AVX2 / plain AVX-512), or AMX + AVX512-BF16."""
    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.setattr(torch.cpu, name, lambda v=request.param: v, raising=False)
    return request.param


def test_auto_picks_bfloat16_only_where_it_is_native(native):
    assert P.cpu_has_native_bf16() is native
    assert P.resolve_precision("auto", CPU) == ("bfloat16" if native else "float32")
    for explicit in ("float32", "float64", "bfloat16"):
        assert P.resolve_precision(explicit, CPU) == explicit
    assert train_plan(TrainConfig(precision="auto"), device=CPU).precision == ("bfloat16" if native else "float32")
    assert ("AMX" in P.cpu_capability()) is native


def test_the_choice_is_said_and_recorded(native, capsys):
    t = TrainConfig(precision="auto")
    record = precision_record(t, train_plan(t, device=CPU), CPU, StageRun("t"))
    resolved = "bfloat16" if native else "float32"
    assert record == {"requested": "auto", "resolved": resolved, "device": "cpu", "cpu": P.cpu_capability()}
    said = capsys.readouterr()
    line = [ln for ln in (said.out + said.err).splitlines() if "precision" in ln]
    assert len(line) == 1 and f"auto -> {resolved}" in line[0]
    assert ("no native bf16" in line[0]) is not native


def test_explicit_bfloat16_without_native_support_says_what_it_costs(native):
    line = P.precision_line("bfloat16", CPU)
    assert "\n" not in line
    if native:
        assert line.startswith("precision bfloat16 (CPU") and "costs" not in line and "emulates" not in line
    else:
        assert "emulates" in line and "float32" in line and "auto" in line


def test_a_gpu_without_bf16_gets_float32(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert P.resolve_precision("auto", torch.device("cuda")) == "float32"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert P.resolve_precision("auto", torch.device("cuda")) == "bfloat16"
