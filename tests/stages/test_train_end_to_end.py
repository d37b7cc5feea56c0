"""stages/train.py, the end-to-end phase 2 (``[train_fusion] encoder = "trained"``) on the tiny pipeline: it writes a
fusion checkpoint and its fine-tuned encoder, the fusion pairs with that encoder only (eval, detect, a refreshed
history store), and its bad starts are refused in one line."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from conftest import one_line_error, sfcli_here
from pipelines.core import stores
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.core.contract import StageError, StageRun
from pipelines.model.checkpoints import fine_tuned_encoder_path, load_encoder_checkpoint, trained_weights
from pipelines.stages.costvolume import costvolume
from pipelines.stages.evaluate import evaluate
from pipelines.stages.features import features
from pipelines.stages.train import train_fusion

Q = dict(quiet=True)

TRAINED = ["--set", "train_fusion.encoder=trained"]


@pytest.fixture(scope="module")
def e2e(tiny_pipeline, tmp_path_factory) -> dict:
    """An end-to-end phase 2 (2 steps) from the tiny pipeline's encoder on its T = 2 history store."""
    t = tiny_pipeline
    root = tmp_path_factory.mktemp("end_to_end")
    out = root / "fusion.pt"
    proc = sfcli_here("train", "--costvolume", t.cv, "--ingest", t.ingest, "--init", str(t.encoder), "--out", str(out),
                 "-c", str(t.config), *TRAINED, "--device", "cpu", "-q")
    assert proc.returncode == 0, proc.stderr
    return {"t": t, "root": root, "fusion": out, "encoder": fine_tuned_encoder_path(out)}


def test_it_writes_the_fusion_and_a_fine_tuned_encoder_that_pairs_with_it(e2e):
    t = e2e["t"]
    fusion, enc, start = load_checkpoint(e2e["fusion"]), load_encoder_checkpoint(e2e["encoder"]), load_checkpoint(
        t.encoder)
    assert fusion["upstream"]["encoder"]["fingerprint"] == enc["fingerprint"] != start["fingerprint"]
    assert fusion["upstream"]["history_encoder"]["fingerprint"] == start["fingerprint"]
    assert enc["upstream"]["encoder"]["fingerprint"] == start["fingerprint"]
    new, old = trained_weights(enc), trained_weights(start)
    assert new.keys() == old.keys()
    moved = [k for k in new if k.startswith("encoder.") and new[k].is_floating_point() and not torch.equal(new[k],
                                                                                                            old[k])]
    assert len(moved) > 10                                         # the image side trained on
    assert all(torch.equal(new[k], old[k]) for k in new if k.startswith(("bev_encoder.", "head.")))  # phase 1's


def test_eval_pairs_the_fusion_with_its_encoder_only(e2e, tmp_path):
    t = e2e["t"]
    stale = ["eval", "--ingest", t.ingest, "--costvolume", t.cv, "--fusion", str(e2e["fusion"]), "--device", "cpu"]
    # no --encoder: the store's is phase 1's
    one_line_error(sfcli_here(*stale, "--out", str(tmp_path / "a")), "encoder")
    one_line_error(sfcli_here(*stale, "--encoder", str(t.encoder), "--out", str(tmp_path / "b")), "encoder")
    proc = sfcli_here(*stale, "--encoder", str(e2e["encoder"]), "--out", str(tmp_path / "c"), "-q")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "c" / "metrics_summary.json").is_file()


def test_detect_takes_the_fine_tuned_encoder_and_refuses_phase_one_s(e2e, tmp_path):
    t = e2e["t"]
    args = ["detect", "--ingest", t.ingest, "--fusion", str(e2e["fusion"]), "--device", "cpu"]
    one_line_error(sfcli_here(*args, "--encoder", str(t.encoder), "--out", str(tmp_path / "d")), "encoder")
    proc = sfcli_here(*args, "--encoder", str(e2e["encoder"]), "--out", str(tmp_path / "e"), "-q")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "e" / "results_nusc.json").is_file()


def test_a_refreshed_history_store_reads_as_the_images_do(e2e):
    """features + costvolume with the fine-tuned encoder: ``eval`` on that store without ``--encoder`` scores what
    ``--encoder`` on it scores (the current map cached in float16 against computed: within the rounding)."""
    t, root, enc = e2e["t"], e2e["root"], e2e["encoder"]
    feats, cv = str(root / "features2.zarr"), str(root / "cv2.zarr")
    features(t.ingest, enc, feats, report=False, overwrite=False, resume=False, device="cpu", run=StageRun("f", **Q))
    costvolume(feats, t.ingest, enc, t.frames, cv, overwrite=False, resume=False, device="cpu", run=StageRun("c", **Q))
    assert stores.upstream_fingerprint(stores.open_store(cv), "encoder") == load_checkpoint(enc)["fingerprint"]
    a, b = (evaluate(t.ingest, root / f"eval-{name}", split=None, costvolume_url=cv, checkpoint=e2e["fusion"],
                     submission=None, device="cpu", run=StageRun("e", **Q), encoder=encoder)["metrics"]
            for name, encoder in (("cached", None), ("images", enc)))
    assert abs(a["nd_score"] - b["nd_score"]) < 0.02 and abs(a["mean_ap"] - b["mean_ap"]) < 0.02


def test_bad_starts_are_refused_in_one_line(e2e, tmp_path):
    t = e2e["t"]
    base = ["train", "--costvolume", t.cv, "--ingest", t.ingest, "-c", str(t.config), *TRAINED, "--device", "cpu"]
    one_line_error(sfcli_here(*base, "--out", str(tmp_path / "a.pt")), "--init")
    other = load_checkpoint(t.encoder)
    other["fingerprint"] = "0" * 16
    save_checkpoint(tmp_path / "other.pt", other)
    one_line_error(sfcli_here(*base, "--init", str(tmp_path / "other.pt"), "--out", str(tmp_path / "b.pt")),
                   "was built with encoder")
    assert not (tmp_path / "a.pt").exists() and not (tmp_path / "b.pt").exists()


def test_a_run_stopped_before_its_encoder_was_written_is_finished_by_resume(e2e, tmp_path):
    """fusion.pt is written first: without fusion.encoder.pt the output counts as interrupted, and --resume writes
    the encoder (the same weights and fingerprint) without training again."""
    import shutil

    t, out = e2e["t"], tmp_path / "fusion.pt"
    for src in (e2e["fusion"], e2e["fusion"].with_name("fusion.log.jsonl")):
        shutil.copy(src, tmp_path / src.name)
    cfg = dataclasses.replace(t.cfg, train_fusion=dataclasses.replace(t.cfg.train_fusion, encoder="trained"))
    train = dict(init=t.encoder, cfg=cfg, split=None, overwrite=False, device="cpu", run=StageRun("t", **Q))
    with pytest.raises(StageError, match="--resume"):
        train_fusion(t.cv, t.ingest, out, resume=False, **train)
    train_fusion(t.cv, t.ingest, out, resume=True, **train)
    a, b = load_checkpoint(e2e["encoder"]), load_checkpoint(fine_tuned_encoder_path(out))
    assert a["fingerprint"] == b["fingerprint"] and a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert load_checkpoint(out)["step"] == load_checkpoint(e2e["fusion"])["step"]     # not trained again


def test_the_fusion_form_is_the_phase_2_run_s_own(e2e, tmp_path):
    """``[model] fusion`` is read from phase 2's config, not the history store's (which fixes the rest of [model]):
    a concat phase 2 on a store built under the residual default trains and records the concat form."""
    t = e2e["t"]
    out = tmp_path / "concat.pt"
    cfg = dataclasses.replace(t.cfg, model=dataclasses.replace(t.cfg.model, fusion="concat"))
    train_fusion(t.cv, t.ingest, out, init=t.encoder, cfg=cfg, split=None, overwrite=False, resume=False,
                 device="cpu", run=StageRun("t", **Q))
    ckpt = load_checkpoint(out)
    m = ckpt["config"]["model"]
    assert (m["fusion"], m["fusion_channels"]) == ("concat", 2 * m["context_channels"])
    assert ckpt["model"]["fusion.fuse.0.weight"].shape[0] == m["fusion_channels"]   # conv-BN-ReLU to that width
