"""The package layering of docs/DESIGN.md section 10.1, read from the imports themselves (``ast``, nothing run).

A package imports only from packages of lower layers (never a peer of its own layer), modules never import each
other in a cycle, and no stage imports another stage except ``stages/common.py`` (and the ``stages/demo/``
package, which runs them all). A stage that is a package (``stages/demo/``: the runner and its budget planner) is
one stage: its modules import each other freely. The order is stated once, here; DESIGN shows the same.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from conftest import REPO

# Lowest first: a package may import from the layers before its own, nothing else.
LAYERS = (("core",), ("data", "model"), ("evaluation", "synth"), ("analysis",), ("inference",), ("stages",),
          ("sfcli",))
SHARED_STAGE_MODULES = ("pipelines.stages.common",)      # every stage may import it
STAGE_RUNNERS = ("pipelines.stages.demo",)               # imports the stages it runs (a package: all its modules)


def module_name(path: Path) -> str:
    """``pipelines/stages/train.py`` -> ``pipelines.stages.train``; a package's ``__init__`` -> the package."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def source_modules() -> dict[str, Path]:
    """Every module of ``pipelines/`` and ``sfcli/`` by dotted name."""
    files = [p for root in ("pipelines", "sfcli") for p in (REPO / root).rglob("*.py")]
    return {module_name(p): p for p in files}


def imported(path: Path, name: str, known: set[str]) -> set[str]:
    """The project modules that module ``name`` (file ``path``) imports, anywhere in it (lazy imports count)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = resolve_relative(node, name, path.name == "__init__.py")
            out |= {f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names}
    return {m for m in (longest_known(x, known) for x in out) if m and m != name}


def resolve_relative(node: ast.ImportFrom, name: str, is_package: bool) -> str:
    """The absolute module of a ``from X import ...`` (relative imports resolved against ``name``)."""
    if not node.level:
        return node.module or ""
    parts = name.split(".") if is_package else name.split(".")[:-1]
    base = parts[:len(parts) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def longest_known(dotted: str, known: set[str]) -> str | None:
    """The longest prefix of ``dotted`` that is a project module (None for third-party imports)."""
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in known:
            return ".".join(parts[:k])
    return None


def package_of(module: str) -> str | None:
    """The layered package of a module: ``pipelines.X...`` -> X, ``sfcli...`` -> sfcli (``pipelines`` itself: None)."""
    parts = module.split(".")
    if parts[0] == "sfcli":
        return "sfcli"
    return parts[1] if len(parts) > 1 else None


def layer_of(package: str) -> int:
    """Index of ``package`` in :data:`LAYERS`."""
    return next(i for i, names in enumerate(LAYERS) if package in names)


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = source_modules()
    known = set(modules)
    return {name: imported(path, name, known) for name, path in modules.items()}


def upward_edges(graph: dict[str, set[str]]) -> list[str]:
    """Every import of a package from its own layer's peers or from a higher layer, as text."""
    bad = []
    for a, targets in graph.items():
        for b in targets:
            pa, pb = package_of(a), package_of(b)
            if pa and pb and pa != pb and layer_of(pb) >= layer_of(pa):
                bad.append(f"{a} -> {b} ({pa} is layer {layer_of(pa)}, {pb} layer {layer_of(pb)})")
    return sorted(bad)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_package_has_a_layer(graph):
    packages = {package_of(m) for m in graph} - {None}
    placed = {p for names in LAYERS for p in names}
    assert packages == placed, f"unplaced: {sorted(packages - placed)}, gone: {sorted(placed - packages)}"


def test_no_package_imports_a_peer_or_a_higher_layer(graph):
    assert upward_edges(graph) == []


def test_no_import_cycle_between_modules(graph):
    assert cycles(graph) == []


def stage_of(module: str) -> str:
    """The stage a module of ``pipelines.stages`` belongs to: ``pipelines.stages.demo.budget`` -> ``...demo``."""
    return ".".join(module.split(".")[:3])


def cross_stage_edges(graph: dict[str, set[str]]) -> list[str]:
    """Every import of one stage by another (the shared modules and the runners' imports allowed), as text."""
    stages = {m for m in graph if m.startswith("pipelines.stages.") and m not in SHARED_STAGE_MODULES}
    return sorted(f"{a} -> {b}" for a in stages if stage_of(a) not in STAGE_RUNNERS
                  for b in graph[a] & stages if stage_of(b) != stage_of(a))


def test_no_stage_imports_another_stage(graph):
    assert cross_stage_edges(graph) == []


def test_the_checks_catch_what_they_forbid():
    """The checks themselves on a hand-made graph: a peer edge, an upward edge and a cycle are all reported."""
    fake = {"pipelines.data.pairs": {"pipelines.model.stereo"}, "pipelines.core.trainer": {"pipelines.evaluation.x"},
            "pipelines.model.a": {"pipelines.model.b"}, "pipelines.model.b": {"pipelines.model.a"},
            "pipelines.stages.train": {"pipelines.core.config"}}
    assert [e.split(" (")[0] for e in upward_edges(fake)] == ["pipelines.core.trainer -> pipelines.evaluation.x",
                                                              "pipelines.data.pairs -> pipelines.model.stereo"]
    assert cycles(fake) == [["pipelines.model.a", "pipelines.model.b"]]
    stages = {"pipelines.stages.train": {"pipelines.stages.common", "pipelines.stages.features"},
              "pipelines.stages.features": set(), "pipelines.stages.common": set(),
              "pipelines.stages.demo": {"pipelines.stages.demo.budget", "pipelines.stages.train"},
              "pipelines.stages.demo.budget": {"pipelines.stages.train"}}
    assert cross_stage_edges(stages) == ["pipelines.stages.train -> pipelines.stages.features"]  # the runner's allowed


def test_design_states_the_same_order():
    text = (REPO / "docs" / "DESIGN.md").read_text()
    section = text[text.index("### 10.1 Layers"):]
    listed = re.findall(r"^\d+\. (.+)$", section, flags=re.M)[:len(LAYERS)]
    assert [tuple(re.findall(r"`(\w+)`", line)) for line in listed] == list(LAYERS)


RUNTIME_IMPORTS = {"numpy", "cv2", "onnxruntime", "zarr", "sfcli_runtime"}  # and the standard library


def test_the_runtime_imports_neither_torch_nor_sfcli():
    """``runtime/sfcli_runtime`` (the sfcli-runtime distribution) imports only numpy, opencv, onnxruntime, zarr,
    itself and the standard library (its tests also run it with torch blocked)."""
    import sys

    for path in (REPO / "runtime" / "sfcli_runtime").rglob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names.add((node.module or "").split(".")[0])
        foreign = names - RUNTIME_IMPORTS - set(sys.stdlib_module_names)
        assert not foreign, (path.name, foreign)
