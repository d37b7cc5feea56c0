"""The tables of :mod:`pipelines.analysis.potential` on the embedded rig: the straight-motion probes against the
closed form. The figures and the whole analysis through the CLI: tests/stages/test_potential.py."""
from __future__ import annotations

import json

import pytest

from oracles import closed_form_potential
from pipelines.analysis import localization as pot
from pipelines.analysis import potential as an
from pipelines.data.rig import load_rig

PROBE_KEYS = {"camera", "column", "depth", "frames", "px_per_m"}


def test_probes_schema_and_values() -> None:
    """45 CAM_FRONT probes at 1600 x 900; non-decreasing in frames; frames = 1 is eq. 3's time form (theta = 0)."""
    probes = json.loads(json.dumps(an.probes(load_rig(1.0))))   # as potential.json holds them
    k = load_rig(1.0).camera("CAM_FRONT").intrinsic
    assert len(probes) == 45 and all(set(p) == PROBE_KEYS and p["camera"] == "CAM_FRONT" for p in probes)
    assert {p["column"] for p in probes} == {round(k[0, 2], 3), round(k[0, 2] + 400, 3), 1590.0}
    assert {p["depth"] for p in probes} == {10.0, 30.0, 50.0} and {p["frames"] for p in probes} == {1, 2, 4, 8, 16}
    by = {(p["column"], p["depth"], p["frames"]): p["px_per_m"] for p in probes}
    for (col, depth, frames), v in by.items():
        if frames > 1:
            assert v >= by[(col, depth, frames // 2)]
        else:
            tx, _, tz = pot.PAPER_STEP
            want = closed_form_potential(col, depth, focal=k[0, 0], cx=k[0, 2], tx=tx, tz=tz)
            assert v == pytest.approx(float(want), rel=1e-3, abs=1e-4)
    assert by[(1590.0, 50.0, 16)] > 4 * by[(1590.0, 50.0, 1)]
