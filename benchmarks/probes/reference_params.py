"""The reference SOLOFusion R50's parameter count per module group, phase 1 and 2 (pipelines/model/reference_params.py).

    python benchmarks/probes/reference_params.py [--out JSON]

Prints JSON: {"reference": {"phase1": {group: n}, "phase2": {...}}, "breakdown", "totals", "fixed_nn_parameters",
"stem_frozen", "source", "provenance"}; the counts are formulas, so the CPU and precision do not enter them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: common
from common import add_out, emit  # noqa: E402

from pipelines.model.reference_params import report  # noqa: E402


def main() -> None:
    p = add_out(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    emit(report(), p.parse_args().out)


if __name__ == "__main__":
    main()
