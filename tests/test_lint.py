"""The maintainer's checks run with the tests: ruff over the whole tree and mypy over pipelines/core and
pipelines/evaluation, both configured in pyproject.toml, so a new finding fails CI."""
import subprocess
import sys

from conftest import REPO


def run_tool(*args: str) -> subprocess.CompletedProcess:
    """``python -m TOOL ARGS`` at the repository root, output captured."""
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_ruff_finds_nothing():
    proc = run_tool("ruff", "check", "--no-cache", ".")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]


def test_mypy_finds_nothing_in_core_and_evaluation():
    proc = run_tool("mypy", "--no-incremental")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
