"""Checkpoints that do not belong together are refused in one line naming both: a phase-2 checkpoint records the
encoder whose maps it was trained on, and eval / detect check it; --init takes only a phase-1 encoder."""
from __future__ import annotations

import dataclasses
import shutil

import pytest
import zarr

from conftest import TINY_TOML, one_line_error, sfcli_here
from pipelines.core.checkpoint import load_checkpoint, save_checkpoint
from pipelines.core.config import load_config
from pipelines.core.contract import StageError
from pipelines.model.checkpoints import require_same_model, trained_on_encoder


def test_the_fusion_checkpoint_records_its_encoder(tiny_pipeline):
    fusion, encoder = load_checkpoint(tiny_pipeline.fusion), load_checkpoint(tiny_pipeline.encoder)
    assert trained_on_encoder(fusion) == encoder["fingerprint"]
    assert zarr.open_group(tiny_pipeline.cv, mode="r").attrs["upstream"]["encoder"]["fingerprint"] == \
        encoder["fingerprint"]


def test_eval_refuses_a_costvolume_of_another_encoder(tiny_pipeline, tmp_path):
    other = tmp_path / "cv-other.zarr"
    shutil.copytree(tiny_pipeline.cv, other)
    group = zarr.open_group(str(other), mode="r+")
    upstream = dict(group.attrs["upstream"])
    upstream["encoder"] = {"fingerprint": "another-encoder"}
    group.attrs["upstream"] = upstream
    result = sfcli_here("eval", "--costvolume", str(other), "--ingest", tiny_pipeline.ingest, "--fusion",
                   str(tiny_pipeline.fusion), "--out", str(tmp_path / "eval"), "--device", "cpu")
    one_line_error(result, str(tiny_pipeline.fusion), "another-encoder", str(other))
    assert not (tmp_path / "eval" / "metrics_summary.json").exists()


def test_detect_refuses_a_fusion_checkpoint_of_another_encoder(tiny_pipeline, tmp_path):
    other = tmp_path / "other-encoder.pt"
    save_checkpoint(other, {**load_checkpoint(tiny_pipeline.encoder), "fingerprint": "another-encoder"})
    result = sfcli_here("detect", "--ingest", tiny_pipeline.ingest, "--encoder", str(other), "--fusion",
                   str(tiny_pipeline.fusion), "--out", str(tmp_path / "detect"), "--device", "cpu")
    one_line_error(result, str(tiny_pipeline.fusion), "another-encoder", str(other))
    assert not (tmp_path / "detect").exists()


def test_init_takes_only_a_phase1_encoder(tiny_pipeline, tmp_path):
    result = sfcli_here("train", "--costvolume", tiny_pipeline.cv, "--ingest", tiny_pipeline.ingest, "--init",
                   str(tiny_pipeline.fusion), "-c", str(tiny_pipeline.config), "--out", str(tmp_path / "f.pt"),
                   "--device", "cpu")
    one_line_error(result, str(tiny_pipeline.fusion), "'fusion'", "'encoder'")
    assert not (tmp_path / "f.pt").exists()


def test_a_phase2_model_of_another_model_section_is_refused(tmp_path):
    enc = load_config(TINY_TOML)
    fus = dataclasses.replace(enc, grid=dataclasses.replace(enc.grid, cell=enc.grid.cell * 2))
    require_same_model(enc, enc, tmp_path / "e.pt", tmp_path / "f.pt")
    with pytest.raises(StageError, match=r"f\.pt: config \[grid\] cell = .* but encoder .*e\.pt has"):
        require_same_model(enc, fus, tmp_path / "e.pt", tmp_path / "f.pt")
