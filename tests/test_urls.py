"""Stores given as fsspec URLs (``file://`` and ``memory://``) through every stage, in-process.

The session's shared tiny pipeline (``tiny_pipeline`` in conftest.py) is the plain-path reference; then, per URL
kind, ingest -> train --stage encoder -> features -> costvolume -> train -> eval run with every *store* (ingest,
features, costvolume) given as a URL, while checkpoints and the eval folder stay local paths (they are files, not
stores). ``memory://`` is process-local, so everything here runs in this process (stage functions, and the CLI
through typer's CliRunner). Each URL store must complete and equal, array for array, the one built from local paths
with the same encoder checkpoint.
"""
import json
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest
import torch
import zarr

from conftest import one_line_error
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint
from pipelines.core.contract import StageRun
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.ingest import ingest
from pipelines.stages.train import train_encoder, train_fusion
from sfcli.cli import app

FRAMES = 2                      # history frames of the costvolume stores
STORES = ("ingest", "features", "cv")
KINDS = ("file", "memory")
ORDER = ["ingest", "train-encoder", "features", "costvolume", "train", "eval"]


def run(name: str) -> StageRun:
    return StageRun(name, quiet=True)


def all_arrays(group: zarr.Group, prefix: str = "") -> dict[str, np.ndarray]:
    """Every array of a store, nested groups included, by path."""
    out = {prefix + name: np.asarray(arr[...]) for name, arr in group.arrays()}
    for name, sub in group.groups():
        out.update(all_arrays(sub, f"{prefix}{name}/"))
    return out


def assert_same_store(url: str, ref: str, min_arrays: int) -> None:
    """Store ``url`` holds exactly the arrays of store ``ref``, value for value, and the same provenance."""
    got, want = stores.open_store(url), stores.open_store(ref)
    a, b = all_arrays(got), all_arrays(want)
    assert sorted(a) == sorted(b)
    assert len(b) >= min_arrays
    for name in b:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=f"{url}: {name}")
    # the fingerprint is of content and provenance, never of the location
    for key in ("stage", "fingerprint", "upstream", "config"):
        assert got.attrs[key] == want.attrs[key], key


@pytest.fixture(scope="module")
def ref(tiny_pipeline, tmp_path_factory) -> dict:
    """The plain-path world: the shared synth, ingest, encoder, features, costvolume (T = FRAMES) and fusion (all
    read-only), and their eval in this module's own folder ``root``."""
    t = tiny_pipeline
    assert t.frames == FRAMES
    root = tmp_path_factory.mktemp("urls")
    p = {"root": root, "cfg": t.cfg, "data": t.data, "ingest": t.ingest, "encoder": t.encoder,
         "features": t.features, "cv": t.cv, "fusion": t.fusion, "eval": root / "eval"}
    evaluate(p["ingest"], p["eval"], split="synth_val", costvolume_url=p["cv"], checkpoint=p["fusion"],
             submission=None, device="cpu", run=run("eval"))
    for key in STORES:
        assert stores.state(p[key]) is True, key
    return p


def base_url(kind: str, root: Path) -> str:
    """Where one URL kind's stores go: ``file://<abs path>`` or a fresh ``memory://`` name."""
    if kind == "file":
        return f"file://{(root / 'file-stores').resolve()}"
    return f"memory://sfcli-test-urls-{uuid.uuid4().hex}"


@pytest.fixture(scope="module", params=KINDS)
def url_world(request, ref) -> dict:
    """Every stage with its stores at URLs of one kind; checkpoints and the eval folder stay local.

    The stages are run here, not asserted: a stage that raises leaves ``errors[stage]`` and the stages after it
    are skipped, so each test names the first stage that failed.
    """
    kind = request.param
    base = base_url(kind, ref["root"])
    local = ref["root"] / f"{kind}-local"
    local.mkdir()
    p = {"kind": kind, "base": base, "ingest": f"{base}/ingest.zarr", "features": f"{base}/features.zarr",
         "cv": f"{base}/cv.zarr", "encoder": local / "encoder.pt", "fusion": local / "fusion.pt",
         "eval": local / "eval", "errors": {}, "summaries": {}}
    cfg = ref["cfg"]
    steps = [
        ("ingest", lambda: ingest(ref["data"], version=None, split=None, out=p["ingest"], cfg=cfg, overwrite=False,
                                  resume=False, run=run("ingest"))),
        ("train-encoder", lambda: train_encoder(p["ingest"], p["encoder"], cfg, split=None, overwrite=False,
                                                resume=False, device="cpu",
                                                       run=run("train-encoder"))),
        # the shared encoder (ref["encoder"]) from here on, so the stores compare with the plain-path ones
        ("features", lambda: features(p["ingest"], ref["encoder"], p["features"], report=False, overwrite=False,
                                      resume=False, device="cpu",
                                             run=run("features"))),
        ("costvolume", lambda: costvolume(p["features"], p["ingest"], ref["encoder"], FRAMES, p["cv"], overwrite=False,
                                                 resume=False, device="cpu", run=run("costvolume"))),
        # phase 2 initialised from the shared encoder, as the demo's (and so the reference's) phase 2
        ("train", lambda: train_fusion(p["cv"], p["ingest"], p["fusion"], init=ref["encoder"], cfg=cfg, split=None,
                                       overwrite=False, resume=False, device="cpu", run=run("train"))),
        ("eval", lambda: evaluate(p["ingest"], p["eval"], split="synth_val", costvolume_url=p["cv"],
                                  checkpoint=p["fusion"], submission=None, device="cpu",
                                         run=run("eval"))),
    ]
    for name, step in steps:
        try:
            p["summaries"][name] = step()
        except Exception as e:  # noqa: BLE001 - recorded, raised again by the test of that stage
            p["errors"][name] = e
            break
    yield p
    if kind == "memory":  # free this module's in-memory stores
        fs = fsspec.filesystem("memory")
        path = base[len("memory://"):]
        if fs.exists(path):
            fs.rm(path, recursive=True)


def require_stage(p: dict, name: str) -> None:
    """Raise the error of stage ``name`` or of the earlier stage that stopped the chain (naming the URL kind)."""
    for stage, err in p["errors"].items():  # at most one: the chain stops at its first failure
        if ORDER.index(stage) <= ORDER.index(name):
            what = "itself" if stage == name else f"before {name!r} could run"
            raise AssertionError(f"{p['kind']}:// stores: stage {stage!r} failed ({what}): "
                                 f"{type(err).__name__}: {err}") from err


# ----------------------------------------------------------------------------- the stages, store by store
def test_ingest_to_url_equals_local(url_world, ref):
    require_stage(url_world, "ingest")
    assert stores.exists(url_world["ingest"]) and stores.state(url_world["ingest"]) is True
    assert_same_store(url_world["ingest"], ref["ingest"], min_arrays=20)
    if url_world["kind"] == "file":  # a file:// store is a plain zarr folder at that path
        assert (Path(url_world["ingest"][len("file://"):]) / "zarr.json").is_file()
    else:  # a memory:// store lives in fsspec's process-wide memory filesystem, not on disk
        assert fsspec.filesystem("memory").exists(url_world["ingest"][len("memory://"):] + "/zarr.json")
        assert not Path(url_world["ingest"]).exists()


def test_train_encoder_from_url_ingest_equals_local(url_world, ref):
    require_stage(url_world, "train-encoder")
    a, b = load_checkpoint(url_world["encoder"]), load_checkpoint(ref["encoder"])
    assert a["complete"] is True and a["stage"] == "encoder" and a["step"] == ref["cfg"].train_encoder.steps
    assert a["fingerprint"] == b["fingerprint"]
    assert a["model"].keys() == b["model"].keys()
    for k in b["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_features_at_url_equals_local(url_world, ref):
    require_stage(url_world, "features")
    assert stores.state(url_world["features"]) is True
    assert_same_store(url_world["features"], ref["features"], min_arrays=4)
    assert stores.rows_done(stores.open_store(url_world["features"])).all()


def test_costvolume_at_url_equals_local(url_world, ref):
    require_stage(url_world, "costvolume")
    assert stores.state(url_world["cv"]) is True
    g = stores.open_store(url_world["cv"])
    assert g.attrs["frames"] == FRAMES and g.attrs["layout"] == "shared" and g["slots"].shape[1] == FRAMES + 1
    assert float(np.abs(np.asarray(g["maps"][...], np.float32)).max()) > 0  # not an all-fill store
    assert_same_store(url_world["cv"], ref["cv"], min_arrays=5)


def test_train_head_on_url_stores_equals_local(url_world, ref):
    require_stage(url_world, "train")
    a, b = load_checkpoint(url_world["fusion"]), load_checkpoint(ref["fusion"])
    assert a["complete"] is True and a["stage"] == "fusion" and a["frames"] == FRAMES
    assert a["fingerprint"] == b["fingerprint"]
    for k in b["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_eval_on_url_stores_writes_metrics(url_world, ref):
    require_stage(url_world, "eval")
    path = url_world["eval"] / "metrics_summary.json"
    assert path.is_file()
    got = json.loads(path.read_text())
    want = json.loads((ref["eval"] / "metrics_summary.json").read_text())
    for key in ("mean_ap", "nd_score", "tp_errors", "label_aps"):
        assert got[key] == want[key], key
    assert url_world["summaries"]["eval"]["metrics"]["nd_score"] == want["nd_score"]


def test_every_url_store_is_complete(url_world):
    require_stage(url_world, "eval")
    for key in STORES:
        assert stores.state(url_world[key]) is True, key


# ----------------------------------------------------------------------------- the CLI, in-process
@pytest.mark.parametrize("key, stage", [("ingest", "ingest"), ("features", "features"), ("cv", "costvolume")])
def test_cli_inspect_describes_url_store(cli, url_world, key, stage):
    require_stage(url_world, "costvolume")
    result = cli.invoke(app, ["inspect", url_world[key], "--json"])
    assert result.exit_code == 0, (result.output, result.exception)
    info = json.loads(result.stdout)
    assert info["kind"] == "store" and info["path"] == url_world[key]
    assert info["stage"] == stage and info["complete"] is True
    assert info["fingerprint"] == stores.open_store(url_world[key]).attrs["fingerprint"]
    assert info["arrays"] and info["stored_bytes"] > 0


def test_cli_missing_url_store_is_one_line_exit_2(cli, url_world, ref):
    require_stage(url_world, "ingest")
    base = url_world["base"]
    missing, out = f"{base}/absent-features.zarr", f"{base}/cv-from-absent.zarr"
    result = cli.invoke(app, ["costvolume", "--frames", str(FRAMES), "--features", missing, "--ingest",
                              url_world["ingest"], "--encoder", str(ref["encoder"]), "--out", out, "--device",
                              "cpu", "-q"])
    one_line_error(result, missing, "sfcli features")
    assert stores.state(out) is None  # nothing written
    missing_ingest = f"{base}/absent-ingest.zarr"
    result = cli.invoke(app, ["features", "--ingest", missing_ingest, "--encoder", str(ref["encoder"]), "--out",
                              f"{base}/features-from-absent.zarr", "--device", "cpu", "-q"])
    one_line_error(result, missing_ingest, "sfcli ingest")
    assert stores.state(f"{base}/features-from-absent.zarr") is None
    missing_cv = f"{base}/absent-cv.zarr"
    for args in (["train", "--costvolume", missing_cv, "--ingest", url_world["ingest"], "--out",
                  str(ref["root"] / "head-from-absent.pt")],
                 ["eval", "--costvolume", missing_cv, "--ingest", url_world["ingest"], "--fusion",
                  str(ref["fusion"]), "--out", str(ref["root"] / "eval-from-absent")]):
        one_line_error(cli.invoke(app, [*args, "--device", "cpu", "-q"]), missing_cv, "sfcli costvolume")
    assert not (ref["root"] / "head-from-absent.pt").exists()
    assert not (ref["root"] / "eval-from-absent" / "metrics_summary.json").exists()


def test_cli_inspect_missing_url_is_one_line_exit_2(cli, url_world):
    missing = f"{url_world['base']}/nothing-here.zarr"
    line = one_line_error(cli.invoke(app, ["inspect", missing, "--json"]), missing)
    assert line.startswith("error:") and "{" not in line  # a refusal, not a JSON description
    assert stores.state(missing) is None  # inspecting creates nothing


def test_cli_profile_with_url_out_writes_nothing_stray(cli, url_world, ref, tmp_path, monkeypatch):
    """``sfcli features --profile --out URL``: a real result (exit 0, trace beside a file:// store) or a one-line
    refusal that writes nothing; never a half-done exit 1 or ``file:`` / ``memory:`` folders in the cwd."""
    require_stage(url_world, "ingest")
    monkeypatch.chdir(tmp_path)
    out = f"{url_world['base']}/features-profiled.zarr"
    result = cli.invoke(app, ["features", "--ingest", url_world["ingest"], "--encoder", str(ref["encoder"]),
                              "--out", out, "--device", "cpu", "-q", "--profile"])
    stray = sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(":"))
    assert not stray, f"--profile --out {out} created {stray} in the working directory"
    if url_world["kind"] == "file":
        assert result.exit_code == 0, result.stderr
        assert Path(out[len("file://"):] + ".trace.json").is_file()
    else:
        assert result.exit_code in (0, 2), result.stderr
        if result.exit_code == 2:
            one_line_error(result, "--profile")
            assert stores.state(out) is None
    if result.exit_code == 0:
        assert stores.state(out) is True
