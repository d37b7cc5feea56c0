"""``runtime/`` builds on its own into the ``sfcli-runtime`` wheel (what ``pip install ./runtime`` installs): the
``sfcli_runtime`` package, the ``sfcli-runtime`` command, and requirements without torch."""
from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import zipfile

from conftest import REPO


def test_the_runtime_wheel_holds_the_package_and_requires_no_torch(tmp_path):
    source = tmp_path / "runtime"  # built from a copy: the build leaves its build/ beside the sources
    shutil.copytree(REPO / "runtime", source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]  # else fetched
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", "-w", str(tmp_path),
                            str(source)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    wheel = zipfile.ZipFile(next(tmp_path.glob("sfcli_runtime-*.whl")))
    names = wheel.namelist()
    modules = {n.split("/")[1] for n in names if n.startswith("sfcli_runtime/")}
    assert {"loop.py", "geometry.py", "decode.py", "history.py", "model.py", "ingest.py", "cli.py"} <= modules
    assert not any(n.startswith(("pipelines/", "sfcli/")) for n in names)
    meta = wheel.read(next(n for n in names if n.endswith("METADATA"))).decode()
    requires = {line.split(":", 1)[1].strip().split(">")[0].split("=")[0].strip()
                for line in meta.splitlines() if line.startswith("Requires-Dist:")}
    assert requires == {"numpy", "onnxruntime", "opencv-python-headless", "zarr"}
    entry = wheel.read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "sfcli-runtime = sfcli_runtime.cli:main" in entry
