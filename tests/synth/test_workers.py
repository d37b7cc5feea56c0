"""``sfcli synth`` renders scenes on several processes: the dataset is the same bytes for any number of workers."""
from __future__ import annotations

from pathlib import Path

from conftest import REPO
from pipelines.core.config import load_config
from pipelines.core.contract import StageRun
from pipelines.synth.writer import generate


def files(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_any_number_of_workers_writes_the_same_bytes(tmp_path):
    cfg = load_config(REPO / "configs" / "tiny.toml").synth
    assert cfg.scenes >= 2
    out = {}
    for workers in (1, 3):
        root = tmp_path / f"w{workers}"
        root.mkdir()
        run = StageRun("synth", quiet=True)
        stats = generate(root, cfg, run, workers=workers)
        assert stats["workers"] == min(workers, cfg.scenes) and run.items == cfg.scenes * cfg.keyframes
        assert {"world", "lidar", "cameras", "jpeg", "tables"} <= set(run.phases)
        out[workers] = files(root)
    assert len(out[1]) > 10 and out[1].keys() == out[3].keys()
    assert [k for k in out[1] if out[1][k] != out[3][k]] == []
