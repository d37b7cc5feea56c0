"""Every script under benchmarks/ (and benchmarks/probes/) imports, takes the one output flag ``--out JSON``, and is
indexed in benchmarks/README.md with every result JSON; benchmarks/common.py's provenance record."""
import json
import subprocess
import sys

import pytest

from conftest import REPO

BENCH = REPO / "benchmarks"
SCRIPTS = sorted(p for p in [*BENCH.glob("*.py"), *(BENCH / "probes").glob("*.py")] if p.name != "common.py")

# One process for all scripts (torch imported once): each runs as ``python SCRIPT --help`` would, its folder first on
# sys.path; prints {script: help text}.
HELP_ALL = """
import contextlib, io, json, runpy, sys
out = {}
start = list(sys.path)
for path in sys.argv[1:]:  # each as a fresh process would: its own folder first, nothing imported by the last one
    sys.path[:] = [path.rsplit("/", 1)[0], *start[1:]]
    sys.modules.pop("common", None)
    sys.argv = [path, "--help"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            runpy.run_path(path, run_name="__main__")
        except SystemExit:
            pass
    out[path] = buf.getvalue()
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    res = subprocess.run([sys.executable, "-c", HELP_ALL, *map(str, SCRIPTS)], capture_output=True, text=True,
                         cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_naming_convention():
    names = [p.name for p in BENCH.glob("*.py") if p.name != "common.py"]
    assert names and all(n.startswith(("bench_", "ablate_")) for n in names), names
    assert {"heading_probe.py", "heading_by_view.py"} <= {p.name for p in (BENCH / "probes").glob("*.py")}


def test_every_script_takes_out(helps):
    assert set(helps) == {str(p) for p in SCRIPTS}
    for path, text in helps.items():
        assert "usage:" in text and "--out JSON" in text, (path, text)
        assert "--json" not in text, path  # the one output flag


def test_the_readme_lists_every_script_and_every_result():
    readme = (BENCH / "README.md").read_text()
    for p in SCRIPTS:
        assert f"`{p.relative_to(BENCH).as_posix()}`" in readme, p.name
    for p in sorted((BENCH / "results").glob("*.json")):
        assert f"`{p.name}`" in readme, p.name
    assert not (BENCH / "results" / "README.md").exists()  # merged into benchmarks/README.md


def test_provenance_has_its_keys_and_emit_writes_it(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    monkeypatch.setattr(sys, "argv", ["bench_x.py", "--out", "r.json"])
    import common

    from pipelines.core.precision import cpu_capability

    prov = common.provenance(precision="float32")
    assert tuple(prov) == common.PROVENANCE_KEYS == ("commit", "dirty", "cpu", "cpu_capability", "precision",
                                                     "torch", "argv")
    commit, dirty = common.git_state()
    assert prov["commit"] == commit and len(commit) == 40 and isinstance(dirty, bool)
    import torch
    assert prov["cpu_capability"] == cpu_capability() and prov["torch"] == torch.__version__
    assert prov["cpu_capability"].startswith(torch.backends.cpu.get_cpu_capability())
    assert prov["precision"] == "float32" and prov["argv"] == ["bench_x.py", "--out", "r.json"] and prov["cpu"]
    out = tmp_path / "sub" / "r.json"
    doc = common.emit({"x": 1}, out)
    assert json.loads(out.read_text()) == json.loads(capsys.readouterr().out) == doc
    assert list(doc) == ["x", "provenance"] and doc["provenance"]["precision"] is None
    assert common.git_state(tmp_path) == (None, None)  # not a checkout
