"""benchmarks/probes/extrapolate_budget.py: the power-law fit recovers a known curve; the CLI reads a training log."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks" / "probes"))
from extrapolate_budget import held_out_points, power_fit  # noqa: E402


def test_power_fit_recovers_the_curve_and_ignores_zero_points():
    samples = np.array([500.0, 1000, 2000, 4000, 8000])
    values = 2e-5 * samples ** 0.9
    values[0] = 0.0  # no detections yet: left out of the log-log fit
    c, k = power_fit(samples, values)
    assert (c, k) == pytest.approx((2e-5, 0.9))


def test_cli_reads_held_out_records_and_sizes_the_target(tmp_path):
    records = [{"step": s, "loss": 1.0, "samples_per_s": 2.0} for s in (500, 1000, 2000)]
    records += [{"step": s, "eval": {"mean_ap": 1e-4 * s}} for s in (500, 1000, 2000)]
    log = tmp_path / "r.log.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert held_out_points(records, "mean_ap")[0].tolist() == [500, 1000, 2000]
    script = REPO / "benchmarks" / "probes" / "extrapolate_budget.py"
    out = subprocess.run([sys.executable, str(script), "--log", str(log), "--targets", "0.4", "--wall-s", "1000",
                          "--out", str(tmp_path / "x.json")], capture_output=True, text=True, check=True)
    doc = json.loads(out.stdout)
    assert json.loads((tmp_path / "x.json").read_text()) == doc and doc["provenance"]["precision"] is None
    assert doc["fit"]["k"] == pytest.approx(1.0) and doc["s_per_step"] == 0.5
    assert doc["needs"]["0.4"] == {"samples": pytest.approx(8000, abs=1), "steps": pytest.approx(4000, abs=1),
                                   "hours": pytest.approx(0.6, abs=0.05)}
