"""Phase 2 (docs/DESIGN.md section 3): cached history volumes -> history fusion -> BEV encoder -> CenterPoint head.

``FusionDetector`` is what ``sfcli train`` (phase 2) trains and ``sfcli eval`` runs. It reads a costvolume store
(``volume [N, T+1, C, H, W]``, ``ages [N, T+1]``) and the ingest store's GT boxes; BEV augmentation
resamples whole volumes and moves the boxes with the same 4x4.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from pipelines.core.config import Config, FusionForm
from pipelines.model.bev import BevEncoder
from pipelines.model.head import CenterPointHead, build_targets, centerpoint_loss
from pipelines.model.layers import conv_bn_relu, rename_legacy_keys


class HistoryFusion(nn.Module):
    """[current, T previous] maps + their ages -> the fused map (SOLOFusion's long-term fusion), in one of two forms
    (``[model] fusion``, docs/DESIGN.md 3.2).

    Both give each frame its age in seconds as an extra channel and a shared 1x1 conv-BN-ReLU (C+1 -> C), then
    stack the (T+1) frames to (T+1) C channels:

    - ``residual``: a 1x1 conv of the stack (-> C), the history's correction, added to the current map. It starts at
      zero, so an untrained fusion passes the current map through: with the BEV encoder and head copied from phase
      1, phase 2 at step 0 is phase 1's single-frame detector. Every one of its weights has a gradient from the
      first step (no normalisation or ReLU after it), so the correction grows at once.
    - ``concat``: the reference's, a 1x1 conv-BN-ReLU of the stack to ``out_channels`` (160 at the R50 config), the
      BEV encoder's phase-2 input width.
    """

    def __init__(self, channels: int, frames: int, *, form: FusionForm = "residual", out_channels: int = 0):
        """``out_channels``: the concat form's width (``residual``: 0, its output is ``channels`` wide)."""
        super().__init__()
        if (form == "residual") != (out_channels == 0) or form not in ("residual", "concat"):
            raise ValueError(f"HistoryFusion: form {form!r} with out_channels {out_channels} "
                             "(residual: 0; concat: > 0)")
        self.form, self.out_channels = form, out_channels or channels  # the fused map's width
        self.per_frame = conv_bn_relu(channels + 1, channels, kernel=1)
        stacked = (frames + 1) * channels
        if form == "residual":
            self.fuse = nn.Conv2d(stacked, channels, 1, bias=False)
            nn.init.zeros_(self.fuse.weight)
        else:
            self.fuse = conv_bn_relu(stacked, out_channels, kernel=1)

    def forward(self, volume: Tensor, ages: Tensor) -> Tensor:
        """volume ``B x (T+1) x C x H x W``, ages ``B x (T+1)`` seconds -> ``B x C' x H x W`` (C' = C, or
        ``out_channels`` for ``concat``)."""
        b, f, c, h, w = volume.shape
        age = ages.to(volume.dtype)[:, :, None, None, None].expand(b, f, 1, h, w)
        x = self.per_frame(torch.cat([volume, age], 2).flatten(0, 1))  # (B F) x C x H x W
        fused = self.fuse(x.view(b, f * c, h, w))
        return volume[:, 0] + fused if self.form == "residual" else fused


def detector_parts(cfg: Config, frames: int) -> tuple[HistoryFusion, BevEncoder, CenterPointHead]:
    """The phase-2 modules after the per-frame maps: history fusion, BEV encoder (phase-2 input width), head."""
    m = cfg.model
    fusion = HistoryFusion(m.context_channels, frames, form=m.fusion,
                           out_channels=m.fusion_channels if m.fusion == "concat" else 0)
    bev = BevEncoder(fusion.out_channels, widths=tuple(m.bev_widths), strides=tuple(m.bev_strides),
                     out_ch=m.bev_out_channels)
    return fusion, bev, CenterPointHead(m.bev_out_channels, share_ch=m.head_channels, head_ch=m.head_channels)


class FusionDetector(nn.Module):
    """History fusion + BEV encoder + the CenterPoint head (the same head class phase 1 uses)."""

    def __init__(self, cfg: Config, frames: int):
        super().__init__()
        self.cfg, self.grid, self.frames = cfg, cfg.grid, frames
        self.fusion, self.bev_encoder, self.head = detector_parts(cfg, frames)

    def forward(self, batch: dict) -> list[dict[str, Tensor]]:
        """Per-task head maps for ``batch['volume']`` ``B x (T+1) x C x H x W``."""
        return self.head(self.bev_encoder(self.fusion(batch["volume"], batch["ages"])))


def init_from(model: nn.Module, state: dict[str, Tensor]) -> list[str]:
    """Copy every tensor of ``state`` whose name and shape match ``model``'s; returns the names copied."""
    own, state = model.state_dict(), rename_legacy_keys(state)
    same = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    own.update(same)
    model.load_state_dict(own)
    return sorted(same)


def phase2_loss(model: FusionDetector, batch: dict) -> tuple[Tensor, dict[str, float]]:
    """CenterPoint loss with the ``[train_fusion]`` velocity weight."""
    preds = model(batch)
    targets = build_targets(batch["boxes"], model.grid, max_objs=model.cfg.data.max_boxes,
                            device=batch["volume"].device)
    det = centerpoint_loss(preds, targets, vel_weight=model.cfg.train_fusion.velocity_weight)
    return det["total"], {"loss_heatmap": float(det["heatmap"].detach()), "loss_bbox": float(det["bbox"].detach())}


