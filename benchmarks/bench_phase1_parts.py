"""Where a phase-1 step goes: forward + backward time of each part of the demo's model, alone, on this CPU.

    python benchmarks/bench_phase1_parts.py [--config C] [--repeats 5] [--out JSON]

Parts, at the demo's shapes (batch 2 x 6 cameras, the config's image size and BEV grid): the backbone, the image
neck + depth net, the stereo neck (current frame, with gradients), the per-frame BEV layers, the BEV encoder and the
CenterPoint head. Each is timed on its own inputs (median of ``--repeats`` after one warm-up), so the parts do not
add up to a step (no splat, stereo correlation, losses or optimiser). To compare two versions, run it with each on
``PYTHONPATH`` in turn, alternating (this machine's speed drifts), and compare only figures from the same rounds.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from bench_dcn import median_ms  # (benchmarks/, the script's folder)
from common import add_out, emit

from pipelines.core.config import load_config
from pipelines.core.precision import cpu_capability
from pipelines.model.encoder import EncoderModel


def image_parts(model: EncoderModel, images: torch.Tensor) -> dict[str, Callable[[], None]]:
    """Backbone, neck + depth net and stereo neck, each forward + backward: images ``[M, 3, H, W]``."""
    enc = model.encoder
    feats = [f.detach().requires_grad_() for f in enc.backbone(images)]   # each M x C_i x H/s x W/s
    params = torch.randn(images.shape[0], 22)

    def depth() -> None:
        d, c = enc.depthnet(enc.neck(feats), params)   # M x D x h x w, M x C x h x w
        (d.sum() + c.sum()).backward()
    parts = {"backbone": lambda: sum(f.sum() for f in enc.backbone(images)).backward(), "neck_depthnet": depth}
    if enc.stereo is not None:
        parts["stereo_neck"] = lambda: enc.stereo.features(feats).sum().backward()
    return parts


def bev_parts(model: EncoderModel, cfg) -> dict[str, Callable[[], None]]:
    """Per-frame BEV layers, BEV encoder and head, each forward + backward on batch-2 maps of the grid."""
    bev = torch.randn(2, cfg.model.context_channels, *cfg.grid.shape, requires_grad=True)   # 2 x C x H x W
    x = torch.randn(2, cfg.model.bev_out_channels, *cfg.grid.shape, requires_grad=True)
    return {"bev_layers": lambda: model.bev_layers(bev).sum().backward(),
            "bev_encoder": lambda: model.bev_encoder(bev).sum().backward(),
            "head": lambda: sum(v.sum() for task in model.head(x) for v in task.values()).backward()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None)
    p.add_argument("--repeats", type=int, default=5)
    a = add_out(p).parse_args()
    torch.manual_seed(0)
    cfg = load_config(a.config)
    model = EncoderModel(cfg).train()
    images = torch.randn(12, 3, *cfg.data.image_size)   # 2 samples x 6 cameras
    parts = {**image_parts(model, images), **bev_parts(model, cfg)}
    emit({"config": a.config or "embedded synthetic", "cpu_capability": cpu_capability(),
          "threads": torch.get_num_threads(),
          "ms": {k: round(median_ms(fn, a.repeats), 1) for k, fn in parts.items()}}, a.out, precision="float32")


if __name__ == "__main__":
    main()
