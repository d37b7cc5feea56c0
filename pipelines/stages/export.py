"""``sfcli export``: a trained encoder + phase-2 pair written as the two ONNX graphs a deployment runs, with the
manifest of the streaming contract (:mod:`pipelines.inference.export`; ``sfcli detect --runtime onnx`` runs it).

The pair is checked as ``sfcli detect`` checks it (the fusion checkpoint must have been trained on this encoder's
maps, with the same ``[model]`` and ``[grid]``). Everything is written into ``<out>.partial`` and renamed onto
``out`` once the graphs are verified, so a killed export never leaves a complete-looking folder.
"""
from __future__ import annotations

from pathlib import Path

import torch

from pipelines.core.config import stored_config
from pipelines.core.contract import StageError, StageRun, atomic_dir, claim_output, dir_bytes
from pipelines.inference.export import DEFAULT_OPSET, MIN_OPSET, Sources, export_model, require_packages
from pipelines.inference.streaming import build_detector
from pipelines.model.checkpoints import load_encoder_checkpoint, load_fusion_checkpoint


def export(checkpoint: Path, fusion: Path, out: Path, *, opset: int = DEFAULT_OPSET, overwrite: bool = False,
           run: StageRun) -> dict:
    """``sfcli export``: write ``frame.onnx``, ``fusion.onnx``, ``config.toml`` and ``manifest.json`` into ``out``."""
    if opset < MIN_OPSET:
        raise StageError(f"--opset {opset}: the exporter writes opset {MIN_OPSET} or newer")
    require_packages(exporting=True)
    out = Path(out)
    claim_output(out, overwrite, False, True if out.exists() else None)
    encoder_ckpt, fusion_ckpt = load_encoder_checkpoint(Path(checkpoint)), load_fusion_checkpoint(Path(fusion))
    detector = build_detector(Path(checkpoint), Path(fusion), torch.device("cpu"))  # refuses a pair that differs
    sources = Sources(str(checkpoint), str(encoder_ckpt["fingerprint"]), str(fusion), str(fusion_ckpt["fingerprint"]))
    run.say(f"T = {detector.frames}, grid {detector.grid.shape}, opset {opset}: exporting the frame and fusion graphs")
    with atomic_dir(out) as tmp:
        with run.phase("export"):
            manifest = export_model(detector, tmp, cfg=stored_config(encoder_ckpt["config"]), sources=sources,
                                    opset=opset)
    diff = manifest["verified_max_abs_difference"]
    run.items, run.item_name, run.bytes_written = 2, "graphs", dir_bytes(out)
    run.extra.update({"graphs": f"{out}/frame.onnx, {out}/fusion.onnx", "manifest": str(out / "manifest.json"),
                      "ONNX Runtime vs torch": f"max |diff| frame {diff['frame']:.2e}, fusion {diff['fusion']:.2e}"})
    return {"manifest": manifest, **run.print_summary()}
