"""What the benchmark scripts share: the repository on ``sys.path``, their one output flag (``--out JSON``), and the
one way they report: the JSON on stdout and, with ``--out``, in a file too, with a ``provenance`` record saying which
code, CPU, precision, torch and command gave the figures.

A script in ``benchmarks/`` imports it as ``common``; one in ``benchmarks/probes/`` puts ``benchmarks/`` on
``sys.path`` first. Either runs from the repository root: ``python benchmarks/X.py``, ``python benchmarks/probes/X.py``.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the checkout's pipelines, also without an installed sfcli
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from pipelines.core.precision import cpu_capability  # noqa: E402

PROVENANCE_KEYS = ("commit", "dirty", "cpu", "cpu_capability", "precision", "torch", "argv")


def add_out(parser: argparse.ArgumentParser, *, required: bool = False,
            help: str = "also write the JSON here") -> argparse.ArgumentParser:
    """Give ``parser`` the benchmarks' one output flag, ``--out JSON`` (a :class:`Path`; ``None`` when not given)."""
    parser.add_argument("--out", type=Path, required=required, default=None, metavar="JSON", help=help)
    return parser


def git_state(repo: Path = REPO) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the checkout: ``git rev-parse HEAD`` and whether a tracked file differs from it
    (``None, None`` outside a git checkout)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                                capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None, None
    return head.stdout.strip(), bool(status.stdout.strip())


def cpu_name() -> str:
    """The CPU model (Linux ``/proc/cpuinfo``), else the platform's name for it."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        return next(ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def provenance(*, precision: str | None = None) -> dict:
    """Where a result comes from: the commit (and whether the tree was dirty), the CPU's model and its capability
    (:func:`pipelines.core.precision.cpu_capability`: ``AVX2``, ``AVX512 + AVX512_BF16 + AMX``, ...), the precision
    the figures ran at (``None``: the script has no one precision), the torch version and the command line."""
    commit, dirty = git_state()
    return {"commit": commit, "dirty": dirty, "cpu": cpu_name(),
            "cpu_capability": cpu_capability(), "precision": precision,
            "torch": torch.__version__, "argv": list(sys.argv)}


def with_provenance(result: dict, *, precision: str | None = None) -> dict:
    """``result`` with its ``provenance`` record (last, so the figures read first)."""
    return {**result, "provenance": provenance(precision=precision)}


def emit(result: dict, out: Path | None, *, precision: str | None = None, echo: bool = True) -> dict:
    """Print ``result`` with its provenance as indented JSON (unless not ``echo``); also write it to ``out`` when
    given (folders made). The document."""
    doc = with_provenance(result, precision=precision)
    text = json.dumps(doc, indent=2)
    if echo:
        print(text)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    return doc
