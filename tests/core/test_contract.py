"""The shared stage contract: output claiming, atomic completion, summaries, store provenance."""
import json

import numpy as np
import pytest

from pipelines.core import stores
from pipelines.core.contract import StageError, StageRun, atomic_dir, atomic_file, claim_output, human_bytes


def test_claim_output_rules(tmp_path):
    assert claim_output(tmp_path / "x", False, False, None) == "new"
    assert claim_output(tmp_path / "x", True, False, True) == "overwrite"
    assert claim_output(tmp_path / "x", False, True, False) == "resume"
    with pytest.raises(StageError, match="--overwrite"):
        claim_output(tmp_path / "x", False, False, True)
    with pytest.raises(StageError, match="--resume"):
        claim_output(tmp_path / "x", False, False, False)
    with pytest.raises(StageError, match="exclude"):
        claim_output(tmp_path / "x", True, True, None)


def test_atomic_dir_moves_into_place_only_on_success(tmp_path):
    final = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_dir(final) as tmp:
            (tmp / "a").write_text("partial")
            raise RuntimeError("killed")
    assert not final.exists() and not (tmp_path / "out.partial").exists()
    with atomic_dir(final) as tmp:
        (tmp / "a").write_text("done")
        assert not final.exists()
    assert (final / "a").read_text() == "done"


def test_atomic_file(tmp_path):
    final = tmp_path / "sub" / "ckpt.pt"
    with atomic_file(final) as tmp:
        tmp.write_bytes(b"123")
        assert not final.exists()
    assert final.read_bytes() == b"123"


def test_stage_run_summary_counts_phases_and_items():
    run = StageRun("x", quiet=True)
    with run.phase("work"):
        items = list(run.track(range(5), 5, "items"))
    run.items = len(items)
    s = run.summary()
    assert items == [0, 1, 2, 3, 4] and s["items"] == 5 and "work" in s["phases_s"]
    assert s["peak_rss_bytes"] > 0 and s["throughput_per_s"] > 0
    assert human_bytes(1536) == "1.5 KB" and human_bytes(12) == "12 B"


def test_a_held_summary_is_returned_without_printing(capsys):
    run = StageRun("x", hold_summary=True)
    run.items = 3
    assert run.print_summary()["items"] == 3 and "x: done" not in capsys.readouterr().err
    run.hold_summary = False
    run.print_summary()
    assert "x: done" in capsys.readouterr().err


@pytest.mark.parametrize("url", ["local", "file", "memory"])
def test_store_provenance_completion_and_ragged(tmp_path, url):
    loc = {"local": str(tmp_path / "s.zarr"), "file": f"file://{tmp_path}/f.zarr",
           "memory": f"memory://{tmp_path.name}/s.zarr"}[url]
    assert stores.state(loc) is None
    g = stores.create_store(loc, "ingest", {"a": 1}, {"dataset": {"fingerprint": "abc"}})
    stores.put(g, "tok", np.array(["ab", "c"]))
    stores.put_ragged(g, "boxes", [np.ones((2, 3)), np.zeros((0, 3)), np.full((1, 3), 2.0)], trailing=(3,))
    stores.empty(g, "done", (3,), bool, chunk_rows=3, fill_value=False)
    stores.mark_done(g, [0, 2])
    assert stores.state(loc) is False
    with pytest.raises(StageError, match="incomplete"):
        stores.require_complete(loc, "ingest", "sfcli ingest")
    fp = stores.finalize(g, {"rows": 3})
    assert stores.state(loc) is True
    h = stores.require_complete(loc, "ingest", "sfcli ingest")
    assert h.attrs["fingerprint"] == fp and h.attrs["upstream"]["dataset"]["fingerprint"] == "abc"
    assert stores.read_ragged(h, "boxes", 0).shape == (2, 3) and len(stores.read_ragged(h, "boxes", 1)) == 0
    np.testing.assert_array_equal(stores.read_ragged(h, "boxes", 2), [[2.0, 2.0, 2.0]])
    assert list(h["tok"][:]) == ["ab", "c"] and stores.rows_done(h).tolist() == [True, False, True]
    with pytest.raises(StageError, match="expected 'features'"):
        stores.require_complete(loc, "features", "sfcli features")


def test_require_complete_on_missing_store_names_the_command(tmp_path):
    with pytest.raises(StageError, match="run `sfcli ingest DATAROOT` first"):
        stores.require_complete(str(tmp_path / "none.zarr"), "ingest", "sfcli ingest DATAROOT")


def test_fingerprint_changes_with_identity(tmp_path):
    a = stores.create_store(str(tmp_path / "a.zarr"), "x", {"k": 1}, {})
    b = stores.create_store(str(tmp_path / "b.zarr"), "x", {"k": 2}, {})
    assert stores.finalize(a, {}) != stores.finalize(b, {})
    json.dumps(dict(a.attrs))  # attributes stay JSON
